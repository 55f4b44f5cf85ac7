"""
One declaration per parameter: :class:`ParamSpec`, and :class:`ParameterSchema` to check a change.

ROS-free. The model's fields (:mod:`piezoworm_ros.core.model.params`), the backends'
settings (:class:`~piezoworm_ros.core.backends.base.BackendParameter`) and the nodes' own
parameters (:mod:`piezoworm_ros.nodes.parameters`) are all ParamSpecs; from them the nodes
declare (:mod:`piezoworm_ros.ros.parameter_schema` makes the ROS descriptors), validate
(:meth:`ParameterSchema.check`) and document (``make docs`` writes docs/parameters.md)::

    SCHEMA = ParameterSchema([
        ParamSpec('chunk_period', 0.05, 'period of the streamed chunks', (0.005, 1.0), 's'),
        ParamSpec('mass', 0.685, 'slide mass', (1e-300, None), 'kg'),   # open above
        ParamSpec('axes', ['x', 'y'], 'names of the axis nodes', read_only=True),
    ], rules)
    reason = SCHEMA.check(proposed, current)   # '' accepts the change as a whole

Types come from the defaults: ``bool``, ``int``, ``float`` (an ``int`` given for a ``float``
is taken), ``str`` and lists of ``str`` or ``float``. A range is inclusive; ``None`` at
either end leaves that end open.

A limit that may be absent (``max_jerk``) is 0 at every interface, since a ROS double
parameter cannot hold infinity portably, and ``math.inf`` in the core (the planner's
:class:`~piezoworm_ros.core.planning.planner.MoveLimits`); :func:`jerk_limit` converts
once, where a parameter becomes a core limit.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
import math
from typing import Any, Callable, Iterable, Mapping

__all__ = ['jerk_limit', 'LIVE', 'NO_LIMIT', 'ParameterSchema', 'ParamSpec', 'READ_ONLY',
           'STARTUP_ONLY']

#: How a parameter may change (:attr:`ParamSpec.access`).
LIVE = 'live'
STARTUP_ONLY = 'startup only'
READ_ONLY = 'read-only'
#: The interface value of a limit that is absent (``max_jerk``: acceleration-limited moves).
NO_LIMIT = 0.0
#: Names of the value types, as the ROS parameter types are called.
_TYPE_NAMES = {bool: 'bool', int: 'integer', float: 'double', str: 'string'}


def jerk_limit(max_jerk: float) -> float:
    """
    Return the core's jerk limit for a ``max_jerk`` parameter value.

    Parameters
    ----------
    max_jerk : float
        The parameter, m/s^3; :data:`NO_LIMIT` (0) for no jerk limit.

    Returns
    -------
    float
        ``max_jerk``, or ``math.inf`` for no jerk limit (the planner's convention).

    """
    return math.inf if max_jerk == NO_LIMIT else float(max_jerk)


def value_range(low: float | None, high: float | None) -> tuple | None:
    """Return the ``range`` of a spec bounded by ``low`` and ``high`` (None: no range)."""
    return None if low is None and high is None else (low, high)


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
        What it is (the unit goes in ``unit``).
    range : (low, high), optional
        Inclusive range of a number; ``None`` at an end leaves it open.
    unit : str
        SI unit of a number ('1' for a ratio; '' where none applies).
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
    unit: str = ''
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

    @property
    def type_name(self) -> str:
        """Name of the type as ROS calls it: ``double``, ``integer``, ``string[]``, ..."""
        if self.kind is list:
            strings = all(isinstance(v, str) for v in self.default)
            return 'string[]' if strings else 'double[]'
        return _TYPE_NAMES[self.kind]

    @property
    def low(self) -> float | None:
        """Least value (None: open)."""
        return None if self.range is None else self.range[0]

    @property
    def high(self) -> float | None:
        """Greatest value (None: open)."""
        return None if self.range is None else self.range[1]

    @property
    def access(self) -> str:
        """How it may change: :data:`READ_ONLY`, :data:`STARTUP_ONLY` or :data:`LIVE`."""
        if self.read_only:
            return READ_ONLY
        return STARTUP_ONLY if self.startup_only else LIVE

    def replace(self, **changes: Any) -> ParamSpec:
        """Return a plain ParamSpec like this one with ``changes`` (e.g. a full ``name``)."""
        values = {f.name: getattr(self, f.name) for f in fields(ParamSpec)}
        values.update(changes)
        return ParamSpec(**values)

    def check(self, value: Any) -> str:
        """Say why ``value`` is not acceptable ('' if it is)."""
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
    A node's parameters: listed once, a change checked as a whole.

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
        """Return every parameter's default."""
        return {n: s.default for n, s in self.specs.items()}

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
        Say why the change ``proposed`` must be refused ('' to accept it whole).

        ``current`` are the values before it (missing ones take their defaults);
        ``started`` refuses changes of ``startup_only`` parameters. Names not in the schema
        (such as ROS's own ``use_sim_time``) are left to ROS.
        """
        for name, value in proposed.items():
            spec = self.specs.get(name)
            if spec is None:
                continue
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
