"""
The nodes' parameter schemas without a node: the axis' sources, rules and reasons; shared names.

The running nodes against the same schemas: test_node_parameters_system.py.
"""
import math

from hypothesis import given, settings
from hypothesis import strategies as st
from piezoworm_ros.core.backends.base import load_backend
from piezoworm_ros.core.errors import ParameterError
from piezoworm_ros.core.model.params import AxisParameters
from piezoworm_ros.nodes.parameters import (axis_config, axis_schema, AXIS_SPECS,
                                            LAB_EFFECT_GROUPS, LIMIT_MEANINGS, LIVE_GROUPS,
                                            STAGE_AXIS_SPECS, stage_schema, STAGE_SPECS)
import pytest

pytestmark = pytest.mark.unit

SIM = axis_schema('sim', load_backend('sim'))
DEFAULTS = SIM.defaults()
STARTUP_ONLY_NODE = ('backend', 'sample_rate_hz', 'batch_period', 'autostart',
                     'realtime_priority', 'loop_cpu', 'require_homing')


@pytest.mark.parametrize('backend', ['sim', 'device'])
def test_the_backend_settings_are_declared_with_its_prefix_range_and_liveness(backend):
    cls = load_backend(backend)
    schema = axis_schema(backend, cls)
    assert cls.parameters
    for key, setting in cls.parameters.items():
        spec = schema.specs[f'{backend}.{key}']
        assert spec.default == setting.default and spec.startup_only == (not setting.live)
        assert (spec.description, spec.unit, spec.range) == (setting.description, setting.unit,
                                                             setting.range)
    assert not any(n.startswith('sim.') for n in schema.specs) or backend == 'sim'


def test_every_axis_parameter_but_sample_rate_is_declared_with_unit_range_and_liveness():
    flat = AxisParameters().to_flat()
    for model in AxisParameters.specs():
        name = model.name
        if name == 'sample_rate':
            assert name not in SIM.specs     # it is sample_rate_hz
            continue
        spec = SIM.specs[name]
        assert spec.default == flat[name] and type(spec.default) is type(flat[name])
        assert (spec.description, spec.unit, spec.range) == (model.description, model.unit,
                                                             model.range)
        assert spec.startup_only == (not name.startswith(LIVE_GROUPS + LAB_EFFECT_GROUPS))
    backend = {f'sim.{key}' for key in load_backend('sim').parameters}
    assert set(SIM.specs) == ({s.name for s in AXIS_SPECS} | {'require_homing'} | backend
                              | set(flat) - {'sample_rate'})


@pytest.mark.parametrize('backend, required', [('sim', False), ('device', True)])
def test_require_homing_defaults_to_the_backend_and_is_startup_only(backend, required):
    spec = axis_schema(backend, load_backend(backend)).specs['require_homing']
    assert spec.default is required and spec.startup_only
    assert "the backend's (true for device, false for sim)" in spec.description


def test_the_defaults_are_accepted_as_a_whole_at_startup_and_build_the_default_axis():
    assert SIM.check(DEFAULTS, {}, started=False) == ''
    params, limits = axis_config(SIM.merged({}, {}))
    assert params == AxisParameters()
    assert limits.travel_min == DEFAULTS['travel_min'] and limits.max_jerk == 5.0


def test_axis_config_takes_the_sample_rate_and_the_limits_from_the_values():
    values = SIM.merged({'sample_rate_hz': 20000, 'max_velocity': 2e-3,
                         'regulator.gain': 3.0e6}, {})
    params, limits = axis_config(values)
    assert params.sample_rate == 20000.0 and params.regulator.gain == 3.0e6
    assert limits.max_velocity == 2e-3


@pytest.mark.parametrize('name', STARTUP_ONLY_NODE + ('sim.seed', 'plant.slide_mass',
                                                      'amplifier.clamp_slew_rate',
                                                      'encoder.noise_std'))
def test_a_valid_change_of_a_startup_only_parameter_is_refused_with_that_reason(name):
    value = {str: 'device', bool: not DEFAULTS[name], int: 1}.get(type(DEFAULTS[name]))
    value = DEFAULTS[name] * 0.99 if value is None else value   # in range: some are at the top
    assert SIM.check({name: value}, DEFAULTS, started=False) == ''
    reason = SIM.check({name: value}, DEFAULTS)
    assert reason.startswith(f'{name}: read at startup only'), reason
    assert 'restart' in reason


@pytest.mark.parametrize('change, words', [
    ({'travel_min': 0.03}, 'travel_min (0.03 m) must be below travel_max (0.025 m)'),
    ({'travel_max': -0.03}, 'must be below travel_max'),
    ({'regulator.gain': 0.0}, 'regulator.gain: must not be zero'),
    ({'supervisor.lower_limit': 9.0}, 'supervisor.'),
    ({'hysteresis.width': 0.12}, 'piezoworm_bench --model lab'),
    ({'disturbance.force_rms': 1e-3}, 'leave disturbance.force_rms at 0.0'),
    ({'tolerance': 0.0}, 'tolerance = 0.0 is outside'),
    ({'max_velocity': -1.0}, 'max_velocity = -1.0 is outside [1e-09, 1.0]'),
    ({'max_velocity': math.nan}, 'max_velocity must be finite'),
    ({'regulator.gain': math.inf}, 'regulator.gain must be finite'),
    ({'sim.load_force': 2000.0}, 'outside [-1000.0, 1000.0]'),
    ({'feedback_rate_hz': 5.0}, 'feedback_rate_hz = 5.0 is outside [10.0, 200.0]'),
    ({'supervisor.start_on_nu': 1}, 'must be a bool'),
])
def test_bad_changes_are_refused_with_the_reason(change, words):
    reason = SIM.check(change, DEFAULTS)
    assert words in reason, reason


def test_the_whole_startup_set_is_checked_not_each_value_against_the_defaults():
    # valid together, refused one at a time against the default travel_max
    both = {'travel_min': 0.03, 'travel_max': 0.04}
    assert SIM.check(dict(DEFAULTS, **both), {}, started=False) == ''
    assert 'travel_min' in SIM.check({'travel_min': 0.03}, {}, started=False)
    # a startup-only value from the parameter file that its group refuses
    reason = SIM.check(dict(DEFAULTS, **{'amplifier.gain': 30.0}), {}, started=False)
    assert 'amplifier.gain' in reason and 'max_output_voltage' in reason
    reason = SIM.check(dict(DEFAULTS, realtime_priority=100), {}, started=False)
    assert 'realtime_priority = 100 is outside [0, 99]' in reason


def test_a_lab_effect_left_at_its_default_is_no_change():
    name = next(n for n in SIM.specs if n.startswith(LAB_EFFECT_GROUPS))
    assert SIM.check({name: DEFAULTS[name]}, DEFAULTS) == ''


@settings(deadline=None)   # a check takes about 1 ms; a loaded machine stalls some far longer
@given(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0))
def test_travel_limits_are_accepted_exactly_when_min_is_below_max(low, high):
    reason = SIM.check({'travel_min': low, 'travel_max': high}, DEFAULTS)
    assert (reason == '') == (low < high), reason


def test_axis_config_raises_the_reason_the_rules_give():
    values = SIM.merged({'travel_min': 0.03}, {})
    with pytest.raises(ParameterError, match='travel_min'):
        axis_config(values)


def test_max_jerk_zero_is_no_jerk_limit_on_the_axis_as_on_the_stage():
    assert SIM.check({'max_jerk': 0.0}, DEFAULTS) == ''
    assert 'max_jerk = -1.0 is outside' in SIM.check({'max_jerk': -1.0}, DEFAULTS)
    _, limits = axis_config(SIM.merged({'max_jerk': 0.0}, {}))
    assert limits.max_jerk == math.inf and limits.move_limits().max_jerk == math.inf
    _, limits = axis_config(SIM.merged({}, {}))
    assert limits.max_jerk == 5.0


def test_a_limit_both_nodes_have_means_the_same_on_both():
    axis = {s.name: s for s in AXIS_SPECS}
    stage = stage_schema(['x', 'y']).specs
    for name, (what, unit, zero) in LIMIT_MEANINGS.items():
        for spec in (axis[name], stage[f'x.{name}']):
            assert spec.unit == unit and spec.description.startswith((what, f'axis x: {what}'))
            assert spec.description.endswith(zero), spec
        assert axis[name].range[1] == stage[f'x.{name}'].range[1]
    assert axis['max_jerk'].range == stage['x.max_jerk'].range == (0.0, 1e6)


def _figures(value):
    """Return the ways a description may write ``value``."""
    return {repr(value), f'{value:g}', f'{value:g}'.replace('e-0', 'e-')}


def test_where_the_nodes_defaults_differ_a_description_says_why():
    axis = {s.name: s for s in AXIS_SPECS}
    stage = {s.name: s for s in STAGE_SPECS + STAGE_AXIS_SPECS}
    differ = [n for n in set(axis) & set(stage) if axis[n].default != stage[n].default]
    assert sorted(differ) == ['max_acceleration', 'max_jerk', 'state_rate_hz', 'tolerance']
    for name in differ:
        a, s = axis[name], stage[name]
        assert (any(f in s.description for f in _figures(a.default))
                or any(f in a.description for f in _figures(s.default))), name
