"""
A parameter schema on a ROS node: descriptors, declaration, the values it holds, startup check.

The specs and the checks are ROS-free (:mod:`piezoworm_ros.core.parameters`); this module
only turns a :class:`~piezoworm_ros.core.parameters.ParamSpec` into a ROS
``ParameterDescriptor`` and applies a schema to a node, so that a change is refused with a
reason and never half-applied::

    node.add_on_set_parameters_callback(on_set)   # checks with SCHEMA.check once built
    declare(node, SCHEMA)          # with the descriptors' checks only (see startup_reason)
    reason = startup_reason(node, SCHEMA)   # the values read at startup, as a whole
    # then, in the on-set-parameters callback:
    reason = SCHEMA.check({p.name: p.value for p in params}, node_values(node, SCHEMA))
"""

from __future__ import annotations

import math
from typing import Iterable

from piezoworm_ros.core.parameters import ParameterSchema, ParamSpec
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType

__all__ = ['declare', 'descriptor', 'node_values', 'READ_ONLY_CONSTRAINT', 'startup_reason',
           'STARTUP_ONLY_CONSTRAINT']

_TYPES = {'bool': ParameterType.PARAMETER_BOOL, 'integer': ParameterType.PARAMETER_INTEGER,
          'double': ParameterType.PARAMETER_DOUBLE, 'string': ParameterType.PARAMETER_STRING,
          'string[]': ParameterType.PARAMETER_STRING_ARRAY,
          'double[]': ParameterType.PARAMETER_DOUBLE_ARRAY}
#: the ends of an IntegerRange left open (a ROS integer parameter is an int64)
_INT64_MIN, _INT64_MAX = -2**63, 2**63 - 1
#: ParameterDescriptor.additional_constraints of what cannot change while the node runs
READ_ONLY_CONSTRAINT = 'read-only: set at startup (parameter file, command line)'
STARTUP_ONLY_CONSTRAINT = ('read at startup only: a later change is refused; set it in the '
                           'parameter file and restart the node')


def descriptor(spec: ParamSpec) -> ParameterDescriptor:
    """
    Build the ROS descriptor of ``spec``: type, description, range, read-only or startup-only.

    The description ends with the unit in brackets, and with "; startup only" for a
    startup-only parameter; open range ends are infinite (int64 limits for an integer).
    """
    unit = f' [{spec.unit}]' if spec.unit else ''
    text = spec.description + unit + ('; startup only' if spec.startup_only else '')
    d = ParameterDescriptor(name=spec.name, type=_TYPES[spec.type_name], description=text,
                            read_only=spec.read_only)
    if spec.read_only:
        d.additional_constraints = READ_ONLY_CONSTRAINT
    elif spec.startup_only:
        d.additional_constraints = STARTUP_ONLY_CONSTRAINT
    if spec.range is not None:
        low, high = spec.range
        if spec.kind is float:
            d.floating_point_range = [FloatingPointRange(
                from_value=-math.inf if low is None else float(low),
                to_value=math.inf if high is None else float(high), step=0.0)]
        elif spec.kind is int:
            d.integer_range = [IntegerRange(
                from_value=_INT64_MIN if low is None else int(low),
                to_value=_INT64_MAX if high is None else int(high), step=1)]
    return d


def declare(node, specs: ParameterSchema | Iterable[ParamSpec]) -> None:
    """
    Declare every parameter of ``specs`` on ``node`` (overrides from the parameter file apply).

    A parameter declared already (one the node reads first to build its schema, such as
    the backend that brings its own settings) is left as it is.
    """
    items = specs.specs.values() if isinstance(specs, ParameterSchema) else specs
    node.declare_parameters('', [(s.name, s.default, descriptor(s)) for s in items
                                 if not node.has_parameter(s.name)])


def node_values(node, schema: ParameterSchema) -> dict:
    """Return every parameter's current value on ``node``."""
    return {n: node.get_parameter(n).value for n in schema.specs if node.has_parameter(n)}


def startup_reason(node, schema: ParameterSchema) -> str:
    """
    Say why the values ``node`` holds after :func:`declare` must be refused ('' to take them).

    The values are checked as a whole. Declaring calls a node's on-set-parameters callback
    once per parameter, so that the rules there would see a parameter file's values against
    the defaults of those not declared yet; a node declares with the descriptors' checks
    only, then calls this.
    """
    return schema.check(node_values(node, schema), {}, started=False)
