"""One way to declare and validate a node's ROS parameters: a table of :class:`ParamSpec`.

A node lists its parameters once (name, default, description, range, whether read-only or
read at startup only); :class:`ParameterSchema` builds the descriptors, declares them on the
node and checks a proposed change as a whole (type, finiteness, range, then the node's own
cross-parameter rules), so that a change is refused with a reason and never half-applied::

    SCHEMA = ParameterSchema([
        ParamSpec('chunk_period', 0.05, 'period of the streamed chunks, s', (0.005, 1.0)),
        ParamSpec('axes', ['x', 'y'], 'names of the axis nodes', read_only=True),
    ])
    SCHEMA.declare(node)          # in __init__, after add_on_set_parameters_callback
    # in the on-set-parameters callback (started=False while declaring, so that a
    # parameter file may set startup-only parameters):
    reason = SCHEMA.check({p.name: p.value for p in params}, SCHEMA.values(node), started)

Types come from the defaults: ``bool``, ``int``, ``float`` (an ``int`` given for a ``float``
is taken), ``str`` and lists of ``str`` or ``float``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Mapping

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType)

__all__ = ['ParamSpec', 'ParameterSchema']

_TYPES = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
          float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING}


@dataclass(frozen=True)
class ParamSpec:
    """One parameter.

    Parameters
    ----------
    name : str
        Full (dotted) name.
    default : bool, int, float, str or list
        Default value; its type is the parameter's.
    description : str
        What it is, with its unit.
    range : (low, high), optional
        Inclusive range of a number.
    read_only : bool
        Set at startup (parameter file, command line) only; ROS refuses later changes.
    startup_only : bool
        Read once at startup; a later change is refused with that reason.
    """

    name: str
    default: Any
    description: str
    range: tuple[float, float] | None = None
    read_only: bool = False
    startup_only: bool = False

    @property
    def kind(self) -> type:
        """The Python type of the value (``list`` for arrays)."""
        return list if isinstance(self.default, (list, tuple)) else type(self.default)

    def descriptor(self) -> ParameterDescriptor:
        """The ROS descriptor (type, description, range, read-only)."""
        if self.kind is list:
            if all(isinstance(v, str) for v in self.default):
                ptype = ParameterType.PARAMETER_STRING_ARRAY
            else:
                ptype = ParameterType.PARAMETER_DOUBLE_ARRAY
        else:
            ptype = _TYPES[self.kind]
        text = self.description + ('; startup only' if self.startup_only else '')
        d = ParameterDescriptor(name=self.name, type=ptype, description=text,
                                read_only=self.read_only)
        if self.range is not None and self.kind is float:
            d.floating_point_range = [FloatingPointRange(
                from_value=float(self.range[0]), to_value=float(self.range[1]), step=0.0)]
        elif self.range is not None and self.kind is int:
            d.integer_range = [IntegerRange(from_value=int(self.range[0]),
                                            to_value=int(self.range[1]), step=1)]
        return d

    def check(self, value: Any) -> str:
        """Why ``value`` is not acceptable ('' if it is)."""
        if self.kind is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                return f'{self.name} must be a number, got {value!r}'
            if not math.isfinite(value):
                return f'{self.name} must be finite, got {value!r}'
        elif self.kind is int:
            if isinstance(value, bool) or not isinstance(value, int):
                return f'{self.name} must be an integer, got {value!r}'
        elif self.kind is list:
            if not isinstance(value, (list, tuple)):
                return f'{self.name} must be a list, got {value!r}'
            return ''
        elif not isinstance(value, self.kind):
            return f'{self.name} must be a {self.kind.__name__}, got {value!r}'
        if self.range is not None and not self.range[0] <= value <= self.range[1]:
            return f'{self.name} = {value!r} is outside [{self.range[0]!r}, {self.range[1]!r}]'
        return ''


class ParameterSchema:
    """A node's parameters: declared once, checked as a whole.

    Parameters
    ----------
    specs : iterable of ParamSpec
        The parameters (unique names).
    rules : callable, optional
        ``rules(values) -> reason`` for what involves several parameters; ``values`` maps
        every name to the value it would have after the change; '' accepts.
    """

    def __init__(self, specs: Iterable[ParamSpec],
                 rules: Callable[[Mapping[str, Any]], str] | None = None) -> None:
        self.specs: dict[str, ParamSpec] = {}
        for spec in specs:
            if spec.name in self.specs:
                raise ValueError(f'parameter {spec.name!r} listed twice')
            self.specs[spec.name] = spec
        self.rules = rules

    def defaults(self) -> dict[str, Any]:
        """Every parameter's default."""
        return {n: s.default for n, s in self.specs.items()}

    def declare(self, node) -> None:
        """Declare every parameter on ``node`` (overrides from the parameter file apply)."""
        node.declare_parameters('', [(s.name, s.default, s.descriptor())
                                     for s in self.specs.values()])

    def values(self, node) -> dict[str, Any]:
        """Every parameter's current value on ``node``."""
        return {n: node.get_parameter(n).value for n in self.specs if node.has_parameter(n)}

    def check(self, proposed: Mapping[str, Any], current: Mapping[str, Any],
              started: bool = True) -> str:
        """Why the change ``proposed`` must be refused ('' to accept it whole).

        ``current`` are the values before it (missing ones take their defaults);
        ``started`` refuses changes of ``startup_only`` parameters.
        """
        for name, value in proposed.items():
            spec = self.specs.get(name)
            if spec is None:
                continue   # not ours (e.g. use_sim_time): ROS handles it
            if started and spec.startup_only and value != current.get(name, spec.default):
                return f'{name} is read at startup only; restart the node to change it'
            reason = spec.check(value)
            if reason:
                return reason
        if self.rules is None:
            return ''
        merged = dict(self.defaults())
        merged.update(current)
        merged.update({n: (float(v) if n in self.specs and self.specs[n].kind is float
                           else v) for n, v in proposed.items()})
        return self.rules(merged)
