"""
One way to declare and validate a node's ROS parameters: a table of :class:`ParamSpec`.

A node lists its parameters once (name, default, description, range, whether read-only or
read at startup only); :class:`ParameterSchema` builds the descriptors, declares them on the
node and checks a proposed change as a whole (type, finiteness, range, then the node's own
cross-parameter rules), so that a change is refused with a reason and never half-applied::

    SCHEMA = ParameterSchema([
        ParamSpec('chunk_period', 0.05, 'period of the streamed chunks, s', (0.005, 1.0)),
        ParamSpec('mass', 0.685, 'slide mass, kg', (1e-300, None)),   # open above
        ParamSpec('axes', ['x', 'y'], 'names of the axis nodes', read_only=True),
    ])
    SCHEMA.declare(node)          # in __init__, the on-set-parameters callback not checking
    reason = SCHEMA.startup_reason(node)   # the values read at startup, as a whole
    # then, in the on-set-parameters callback:
    reason = SCHEMA.check({p.name: p.value for p in params}, SCHEMA.values(node))

Types come from the defaults: ``bool``, ``int``, ``float`` (an ``int`` given for a ``float``
is taken), ``str`` and lists of ``str`` or ``float``. A range is inclusive; ``None`` at
either end leaves that end open.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Any, Callable, Iterable, Mapping

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType

__all__ = ['ParamSpec', 'ParameterSchema']

_TYPES = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
          float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING}
#: the ends of an IntegerRange left open (a ROS integer parameter is an int64)
_INT64_MIN, _INT64_MAX = -2**63, 2**63 - 1
#: ParameterDescriptor.additional_constraints of what cannot change while the node runs
READ_ONLY_CONSTRAINT = 'read-only: set at startup (parameter file, command line)'
STARTUP_ONLY_CONSTRAINT = ('read at startup only: a later change is refused; set it in the '
                           'parameter file and restart the node')


@dataclass(frozen=True)
class ParamSpec:
    """
    One parameter.

    Parameters
    ----------
    name : str
        Full (dotted) name.
    default : bool, int, float, str or list
        Default value; its type is the parameter's.
    description : str
        What it is, with its unit.
    range : (low, high), optional
        Inclusive range of a number; ``None`` at an end leaves it open.
    read_only : bool
        Set at startup (parameter file, command line) only; ROS refuses later changes.
    startup_only : bool
        Read once at startup; a later change is refused with that reason (by
        :meth:`ParameterSchema.check`, so that the reason says so, unlike ROS's read-only
        refusal).

    """

    name: str
    default: Any
    description: str
    range: tuple[float | None, float | None] | None = None  # noqa: A003 (ROS's name)
    read_only: bool = False
    startup_only: bool = False

    def __post_init__(self) -> None:
        if self.range is not None:
            low, high = self.range
            if low is not None and high is not None and not low <= high:
                raise ValueError(f'{self.name}: range {self.range!r} is empty')

    @property
    def kind(self) -> type:
        """Python type of the value (``list`` for arrays)."""
        return list if isinstance(self.default, (list, tuple)) else type(self.default)

    def descriptor(self) -> ParameterDescriptor:
        """Build the ROS descriptor: type, description, range, read-only or startup-only."""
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
        if self.read_only:
            d.additional_constraints = READ_ONLY_CONSTRAINT
        elif self.startup_only:
            d.additional_constraints = STARTUP_ONLY_CONSTRAINT
        if self.range is not None:
            low, high = self.range
            if self.kind is float:
                d.floating_point_range = [FloatingPointRange(
                    from_value=-math.inf if low is None else float(low),
                    to_value=math.inf if high is None else float(high), step=0.0)]
            elif self.kind is int:
                d.integer_range = [IntegerRange(
                    from_value=_INT64_MIN if low is None else int(low),
                    to_value=_INT64_MAX if high is None else int(high), step=1)]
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
        if self.range is None:
            return ''
        low, high = self.range
        if low is not None and high is not None:
            if not low <= value <= high:
                return f'{self.name} = {value!r} is outside [{low!r}, {high!r}]'
        elif low is not None and not value >= low:
            return f'{self.name} = {value!r} is below its least value {low!r}'
        elif high is not None and not value <= high:
            return f'{self.name} = {value!r} is above its greatest value {high!r}'
        return ''


class ParameterSchema:
    """
    A node's parameters: declared once, checked as a whole.

    Parameters
    ----------
    specs : iterable of ParamSpec
        The parameters (unique names).
    rules : callable, optional
        ``rules(values) -> reason`` for what involves several parameters; ``values`` maps
        every name to the value it would have after the change (see :meth:`merged`); ''
        accepts. It runs only once every value has passed its own spec.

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
        """
        Declare every parameter on ``node`` (overrides from the parameter file apply).

        A parameter declared already (one the node reads first to build its schema, such as
        the backend that brings its own settings) is left as it is.
        """
        node.declare_parameters('', [(s.name, s.default, s.descriptor())
                                     for s in self.specs.values()
                                     if not node.has_parameter(s.name)])

    def startup_reason(self, node) -> str:
        """
        Say why the values ``node`` holds after :meth:`declare` must be refused ('' to take them).

        The values are checked as a whole.

        Declaring calls a node's on-set-parameters callback once per parameter, so that the
        rules there would see a parameter file's values against the defaults of those not
        declared yet; a node declares with the descriptors' checks only, then calls this.
        """
        return self.check(self.values(node), {}, started=False)

    def values(self, node) -> dict[str, Any]:
        """Every parameter's current value on ``node``."""
        return {n: node.get_parameter(n).value for n in self.specs if node.has_parameter(n)}

    def merged(self, proposed: Mapping[str, Any], current: Mapping[str, Any]) -> dict:
        """
        Return every parameter's value after the change ``proposed`` to ``current``.

        Missing ones take their defaults; an ``int`` given for a ``float`` becomes a
        ``float``.
        """
        merged = dict(self.defaults())
        merged.update(current)
        merged.update({n: (float(v) if n in self.specs and self.specs[n].kind is float
                           and isinstance(v, int) and not isinstance(v, bool) else v)
                       for n, v in proposed.items()})
        return merged

    def check(self, proposed: Mapping[str, Any], current: Mapping[str, Any],
              started: bool = True) -> str:
        """
        Why the change ``proposed`` must be refused ('' to accept it whole).

        ``current`` are the values before it (missing ones take their defaults);
        ``started`` refuses changes of ``startup_only`` parameters.
        """
        for name, value in proposed.items():
            spec = self.specs.get(name)
            if spec is None:
                continue   # not ours (e.g. use_sim_time): ROS handles it
            now = current.get(name, spec.default)
            if started and spec.startup_only and value != now:
                return (f'{name}: read at startup only (running with {now!r}); set it in '
                        'the parameter file and restart the node')
            reason = spec.check(value)
            if reason:
                return reason
        if self.rules is None:
            return ''
        return self.rules(self.merged(proposed, current))
