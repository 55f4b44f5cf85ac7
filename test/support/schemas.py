"""The small parameter schema the schema tests check, with and without a node."""
from piezoworm_ros.core.parameters import ParameterSchema, ParamSpec


def rules(v):
    """Refuse low not below high (the cross-parameter rule of :data:`SCHEMA`)."""
    return '' if v['low'] < v['high'] else f'low ({v["low"]!r}) must be below high'


SCHEMA = ParameterSchema([
    ParamSpec('low', 0.0, 'low end', (-1.0, 1.0), 'm'),
    ParamSpec('high', 0.5, 'high end', (-1.0, 1.0), 'm'),
    ParamSpec('count', 3, 'a count', (1, 10)),
    ParamSpec('mode', 'sim', 'backend', startup_only=True),
    ParamSpec('names', ['x', 'y'], 'axis names', read_only=True),
    ParamSpec('mass', 0.5, 'a mass', (1e-300, None), 'kg'),         # open above
    ParamSpec('slope', -0.05, 'a slope', (None, -1e-300), 'N/V'),   # open below
    ParamSpec('cpu', -1, 'a CPU, -1 = any', (-1, None)),            # integer open above
    ParamSpec('gain', 1.0, 'a gain with no range'),
], rules)
