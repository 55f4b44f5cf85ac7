"""Parameter validation and the closed-loop simulation."""


import numpy as np
from numpy.testing import assert_allclose
from piezoworm_ros.core.errors import ParameterError
from piezoworm_ros.core.model.params import (AmplifierParameters, AxisParameters,
                                             EncoderParameters, PlantParameters,
                                             SupervisorParameters)
from piezoworm_ros.core.simulation import (AxisSimulation, CLAMP_NC, CLAMP_NU, CLAMP_SWITCHING,
                                           engaged_clamp, StageSimulation)
import pytest

pytestmark = pytest.mark.unit


@pytest.mark.parametrize('factory, name', [
    (lambda: PlantParameters(slide_mass=-0.1), 'plant.slide_mass'),
    (lambda: PlantParameters(nu_clamp_mass=0.0), 'plant.nu_clamp_mass'),
    (lambda: PlantParameters(nu_threshold_voltage=190.0), 'plant.nc_threshold_voltage'),
    (lambda: PlantParameters(nc_friction_slope=0.05), 'plant.nc_friction_slope'),
    (lambda: PlantParameters(extender_stiffness=float('nan')), 'plant.extender_stiffness'),
    (lambda: AxisParameters(sample_rate=0.0), 'sample_rate'),
    (lambda: AxisParameters(sample_rate=-10.0), 'sample_rate'),
    (lambda: SupervisorParameters(lower_limit=8.5), 'supervisor.upper_limit'),
    (lambda: SupervisorParameters(restore_margin=4.0), 'supervisor.restore_margin'),
    (lambda: SupervisorParameters(initial_extender_signal=9.0),
     'supervisor.initial_extender_signal'),
    (lambda: AmplifierParameters(clamp_slew_rate=0.0), 'amplifier.clamp_slew_rate'),
    (lambda: EncoderParameters(noise_std=-1e-9), 'encoder.noise_std'),
    (lambda: AxisParameters(amplifier=AmplifierParameters(gain=30.0)), 'amplifier.gain'),
])
def test_inconsistent_parameters_raise_naming_the_parameter(factory, name):
    with pytest.raises(ParameterError, match=name.replace('.', r'\.')):
        factory()


def test_flat_names_round_trip_and_refuse_unknown():
    params = AxisParameters()
    flat = params.to_flat()
    assert flat['plant.slide_mass'] == 0.685 and flat['sample_rate'] == 10_000.0
    changed = AxisParameters.from_flat({'plant.slide_mass': 1.0, 'sample_rate': 5000.0})
    assert changed.plant.slide_mass == 1.0 and changed.sample_time == 2e-4
    assert AxisParameters.from_flat(flat) == params
    with pytest.raises(ParameterError, match='plant.no_such'):
        AxisParameters.from_flat({'plant.no_such': 1.0})
    described = {s.name: s for s in AxisParameters.specs()}
    assert list(described) == list(flat)
    assert described['plant.slide_mass'].unit == 'kg'


def test_simulation_is_reproducible_per_seed():
    ref = np.full(300, 0.2e-6)
    a = AxisSimulation(seed=3).run(ref)
    b = AxisSimulation(seed=3).run(ref)
    c = AxisSimulation(seed=4).run(ref)
    assert_allclose(a.position, b.position, rtol=0, atol=0)
    assert not np.array_equal(a.measured, c.measured)


def test_simulation_runs_continue_from_the_current_state():
    ref = np.full(400, 0.3e-6)
    whole = AxisSimulation(seed=1).run(ref)
    sim = AxisSimulation(seed=1)
    first, second = sim.run(ref[:150]), sim.run(ref[150:])
    assert_allclose(np.concatenate([first.position, second.position]), whole.position,
                    rtol=0, atol=1e-18)
    assert_allclose(second.time[0], 150 * sim.sample_time)


def test_refuses_non_finite_reference():
    with pytest.raises(ParameterError, match='reference'):
        AxisSimulation().run(np.array([0.0, np.nan]))


def test_tracks_a_sine_through_clamp_switches():
    sim = AxisSimulation(seed=0)
    t = np.arange(6000) * sim.sample_time
    ref = 10e-6 * (1 - np.cos(2 * np.pi * t))
    trace = sim.run(ref)
    assert trace.switch_count[-1] >= 2
    assert np.max(np.abs(trace.true_error)) < 1e-6
    assert set(np.unique(trace.engaged_clamp)) <= {CLAMP_NC, CLAMP_NU, CLAMP_SWITCHING}
    assert CLAMP_SWITCHING in trace.engaged_clamp and CLAMP_NC in trace.engaged_clamp


def test_engaged_clamp_from_voltage():
    assert list(engaged_clamp([0.0, 20.0, 100.0, 180.0, 200.0], 20.0, 180.0)) == [
        CLAMP_NC, CLAMP_NC, CLAMP_SWITCHING, CLAMP_NU, CLAMP_NU]


def test_stage_lower_axis_carries_the_upper_axis():
    stage = StageSimulation(seed=0, carried_mass=1.0)
    assert_allclose(stage.x.params.plant.slide_mass, 0.685 + 1.0)
    assert_allclose(stage.y.params.plant.slide_mass, 0.685)
    with pytest.raises(ParameterError, match='carried_mass'):
        StageSimulation(carried_mass=-1.0)
    tx, ty = stage.run(np.full(200, 0.1e-6), np.full(200, -0.1e-6))
    assert tx.position[-1] > 0 > ty.position[-1]


def test_lower_axis_plant_adds_the_carried_mass_and_the_stage_uses_it():
    from piezoworm_ros.core.simulation import (DEFAULT_CARRIED_MASS, lower_axis_plant,
                                               StageSimulation)
    params = AxisParameters()
    lower = lower_axis_plant(params)
    assert lower.slide_mass == params.plant.slide_mass + DEFAULT_CARRIED_MASS
    assert StageSimulation(params, params).x.params.plant == lower
    with pytest.raises(ParameterError, match='carried_mass'):
        lower_axis_plant(params, -1.0)
