"""Tests of the linearised, ZOH-discretised plant (eq. 9)."""

import dataclasses

import numpy as np
from numpy.testing import assert_allclose
from piezoworm_ros.core.control.linearise import continuous_state_space, dc_gain, discrete_plant_tf
from piezoworm_ros.core.errors import ParameterError
from piezoworm_ros.core.model.params import PlantParameters
import pytest
from scipy.signal import dlsim

pytestmark = pytest.mark.unit

EQ9_NUM = [0.0, 0.282, 0.363, 0.315, 0.139]
EQ9_DEN = [1.0, -0.407, 0.436, 0.102, 0.544]


def test_default_parameters_reproduce_eq9():
    num, den = discrete_plant_tf(PlantParameters())
    assert num.shape == (5,) and den.shape == (5,)
    assert den[0] == 1.0 and num[0] == 0.0
    assert_allclose(num, EQ9_NUM, atol=0.005)
    assert_allclose(den, EQ9_DEN, atol=0.005)


def test_dc_gain_is_0656_um_per_signal_volt():
    num, den = discrete_plant_tf(PlantParameters())
    assert_allclose(dc_gain(num, den), 0.656, atol=0.001)
    # Static check from first principles: the extender drives two flexures in series with k_p.
    p = PlantParameters()
    k_nu, k_nc, k_p = p.nu_flexure_stiffness, p.nc_flexure_stiffness, p.extender_stiffness
    force = p.extender_force_per_volt * 20.0
    static_um = 1e6 * force * k_nc / (k_nu * k_nc + k_p * (k_nu + k_nc))
    assert_allclose(dc_gain(num, den), static_um, rtol=1e-9)


def test_continuous_dc_gain_matches_discrete():
    a, b, c, d = continuous_state_space(PlantParameters(), output_scale=1e6)
    continuous = float((d - c @ np.linalg.solve(a, b))[0, 0])
    num, den = discrete_plant_tf(PlantParameters())
    assert_allclose(continuous, dc_gain(num, den), rtol=1e-9)


def test_transfer_function_step_matches_zoh_state_space_simulation():
    """The returned coefficients describe the same system as the discretised matrices."""
    from scipy.signal import cont2discrete
    plant = PlantParameters()
    a, b, c, d = continuous_state_space(plant, output_scale=1e6)
    sys_d = cont2discrete((a, b, c, d), 1e-4, method='zoh')
    u = np.ones(200)
    _, y_ss, _ = dlsim(sys_d[:4] + (1e-4,), u)
    num, den = discrete_plant_tf(plant)
    y_tf = np.zeros_like(u)
    for n in range(len(u)):
        acc = sum(num[k] * u[n - k] for k in range(1, 5) if n - k >= 0)
        acc -= sum(den[k] * y_tf[n - k] for k in range(1, 5) if n - k >= 0)
        y_tf[n] = acc
    assert_allclose(y_tf, y_ss.ravel(), atol=1e-9)


def test_nc_engaged_plant_is_negative_of_nu_plant():
    num_nu, den_nu = discrete_plant_tf(PlantParameters())
    num_nc, den_nc = discrete_plant_tf(PlantParameters(), engaged_clamp='NC')
    assert_allclose(num_nc, -num_nu, atol=1e-12)
    assert_allclose(den_nc, den_nu, atol=1e-12)


def test_heavier_slide_changes_coefficients():
    """The model really depends on its parameters (this test fails on a hard-coded eq. 9)."""
    heavy = dataclasses.replace(PlantParameters(), slide_mass=2.0)
    num, den = discrete_plant_tf(heavy)
    assert np.max(np.abs(den - np.array(EQ9_DEN))) > 0.05
    # DC gain does not depend on masses.
    assert_allclose(dc_gain(num, den), 0.656, atol=0.001)


def test_gain_and_sample_time_scale():
    num20, den20 = discrete_plant_tf(PlantParameters(), amplifier_gain=20.0)
    num10, den10 = discrete_plant_tf(PlantParameters(), amplifier_gain=10.0)
    assert_allclose(num10, num20 / 2.0, atol=1e-12)
    assert_allclose(den10, den20, atol=1e-12)
    num_slow, den_slow = discrete_plant_tf(PlantParameters(), sample_time=1e-3)
    assert_allclose(dc_gain(num_slow, den_slow), dc_gain(num20, den20), rtol=1e-9)


@pytest.mark.parametrize('kwargs, name', [
    ({'sample_time': 0.0}, 'sample_time'),
    ({'sample_time': -1e-4}, 'sample_time'),
    ({'amplifier_gain': float('nan')}, 'amplifier_gain'),
    ({'engaged_clamp': 'XX'}, 'engaged_clamp'),
])
def test_invalid_arguments_name_the_parameter(kwargs, name):
    with pytest.raises(ParameterError, match=name):
        discrete_plant_tf(PlantParameters(), **kwargs)


def test_dc_gain_pole_at_one_raises():
    with pytest.raises(ZeroDivisionError):
        dc_gain([0.0, 1.0], [1.0, -1.0])
