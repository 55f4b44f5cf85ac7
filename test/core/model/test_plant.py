"""Plant model: linear agreement, stick/slip boundary, clamp capacity, force balance."""

import dataclasses

import numpy as np
from numpy.testing import assert_allclose, assert_array_equal
from piezoworm_ros.core import simulation
from piezoworm_ros.core.control.controller import controller_step
from piezoworm_ros.core.control.linearise import discrete_plant_tf
from piezoworm_ros.core.model import hysteresis, plant as P
from piezoworm_ros.core.model.params import AmplifierParameters, PlantParameters
from piezoworm_ros.core.model.plant import PiezowormPlant
from piezoworm_ros.core.model.reference_model import replay
from piezoworm_ros.core.planning.paper_profiles import sine
from piezoworm_ros.core.simulation import AxisSimulation
import pytest
import scipy.signal

pytestmark = pytest.mark.unit

H = 1e-4
FAST_AMP = AmplifierParameters(extender_slew_rate=1e12, clamp_slew_rate=1e12)


def make_plant(plant=None, amplifier=FAST_AMP, extender=5.0, clamp=10.0):
    return PiezowormPlant(plant or PlantParameters(), amplifier, H, extender, clamp)


def test_rest_is_an_equilibrium():
    p = make_plant()
    start = p.state.copy()
    for _ in range(200):
        p.step(5.0, 10.0)
    assert_allclose(p.state[[P.X_NU, P.X_NC, P.X_S]], start[[P.X_NU, P.X_NC, P.X_S]],
                    atol=1e-15)
    assert_allclose(p.state[[P.V_NU, P.V_NC, P.V_S]], 0.0, atol=1e-12)
    assert list(p.contact[:2]) == [P.STUCK, P.SLIP]


@pytest.mark.parametrize('delta', [0.01, 0.03, -0.02])
def test_nonlinear_matches_eq9_while_nu_clamp_holds(delta):
    """Small extender steps (no slip): the slide follows the linear ZOH model of eq. 9."""
    p = make_plant()
    n = 300
    signal = np.full(n, 5.0 + delta)
    positions = np.empty(n + 1)
    positions[0] = p.slide_position
    for k in range(n):
        p.step(signal[k], 10.0)
        positions[k + 1] = p.slide_position
        assert p.contact[P.CONTACT_NU] == P.STUCK
    num, den = discrete_plant_tf(PlantParameters(), 20.0, H)
    _, linear_um = scipy.signal.dlsim((num, den, H), np.full(n + 1, delta))
    assert_allclose(positions * 1e6, linear_um[:, 0], rtol=1e-6, atol=1e-9)


def test_nc_clamp_mirrors_nu_clamp():
    """With the NC clamp engaged the same extender change moves the slide the other way."""
    nu = make_plant(clamp=10.0)
    nc = make_plant(clamp=0.0)
    for _ in range(400):
        nu.step(5.02, 10.0)
        nc.step(5.02, 0.0)
    assert nu.slide_position > 0
    assert_allclose(nc.slide_position, -nu.slide_position, rtol=1e-6)


@pytest.mark.parametrize('voltage, nu, nc', [
    (0.0, 0.0, 0.0533 * 180), (20.0, 0.0, 0.0533 * 160), (100.0, 0.0533 * 80, 0.0533 * 80),
    (180.0, 0.0533 * 160, 0.0), (200.0, 0.0533 * 180, 0.0)])
def test_clamp_capacity_follows_eq7(voltage, nu, nc):
    params = PlantParameters()
    assert_allclose(params.nu_capacity(voltage), nu, atol=1e-12)
    assert_allclose(params.nc_capacity(voltage), nc, atol=1e-12)
    scalars = P.scalar_vector(params, AmplifierParameters(), H)
    assert_allclose(P._capacity(scalars, voltage), (nu, nc), atol=1e-12)


def stiffness_nu_holding(params):
    """Compute the static stiffness of the slide with the NU clamp stuck and the NC clamp free."""
    k, kp = params.nu_flexure_stiffness, params.extender_stiffness
    knc = params.nc_flexure_stiffness
    return k + kp * knc / (kp + knc)


@pytest.mark.parametrize('fraction', [0.2, 0.9, 0.98])
def test_load_below_capacity_holds_with_static_force_balance(fraction):
    """Below the clamp's capacity the slide deflects elastically: F_L = k_eff x."""
    params = PlantParameters()
    p = make_plant(params)
    load = fraction * params.nu_capacity(200.0)
    ramp = np.linspace(0.0, load, 200)     # a slow ramp: no dynamic overshoot of the force
    for f in ramp:
        p.step(5.0, 10.0, f)
    for _ in range(3000):
        p.step(5.0, 10.0, load)
    assert p.contact[P.CONTACT_NU] == P.STUCK
    assert_allclose(p.slide_position, load / stiffness_nu_holding(params), rtol=1e-4)
    assert abs(p.slide_velocity) < 1e-6


@pytest.mark.parametrize('fraction', [1.001, 1.05, 2.0])
def test_load_above_capacity_slips(fraction):
    """Above the capacity the clamp slips: the slide runs away, opposed by F_max."""
    params = PlantParameters()
    p = make_plant(params)
    capacity = params.nu_capacity(200.0)
    load = fraction * capacity
    for f in np.linspace(0.0, load, 200):
        p.step(5.0, 10.0, f)
    for _ in range(500):
        p.step(5.0, 10.0, load)
    assert p.contact[P.CONTACT_NU] == P.SLIP
    assert p.slide_velocity > 0.0
    # sliding: the slide's acceleration is (F_L - F_max) / m_s
    v0 = p.slide_velocity
    p.step(5.0, 10.0, load)
    assert_allclose((p.slide_velocity - v0) / H, (load - capacity) / params.slide_mass,
                    rtol=1e-3)


def mechanical_energy(params, state, piezo_volts):
    """Kinetic energy plus flexure and extender strain energy (J), NU clamp stuck."""
    x_nu, v_nu, x_nc, v_nc, _, v_s = state[:6]
    free_length = params.extender_force_per_volt * piezo_volts / params.extender_stiffness
    return (0.5 * (params.nu_clamp_mass + params.slide_mass) * v_s ** 2
            + 0.5 * params.nc_clamp_mass * v_nc ** 2
            + 0.5 * params.nu_flexure_stiffness * x_nu ** 2
            + 0.5 * params.nc_flexure_stiffness * x_nc ** 2
            + 0.5 * params.extender_stiffness * (x_nu - x_nc - free_length) ** 2)


def excess_energy(params, state, piezo_volts):
    """Energy above the static equilibrium at the same extender voltage (J)."""
    rest = make_plant(params, extender=piezo_volts / 20.0)
    return (mechanical_energy(params, state, piezo_volts)
            - mechanical_energy(params, rest.state, piezo_volts))


@pytest.mark.parametrize('damping, decays', [(0.0, False), (258.0, True)])
def test_energy_balance_after_an_extender_step(damping, decays):
    """NU clamp stuck: undamped flexures keep the step's energy, damped ones dissipate it."""
    params = dataclasses.replace(PlantParameters(), nu_flexure_damping=damping,
                                 nc_flexure_damping=damping)
    p = make_plant(params)
    volts = 5.01 * 20
    p.step(5.01, 10.0)                  # the step's work goes in during this sample
    initial = excess_energy(params, p.state, volts)
    assert initial > 0.0
    energies = []
    for _ in range(300):
        p.step(5.01, 10.0)
        assert p.contact[P.CONTACT_NU] == P.STUCK
        energies.append(excess_energy(params, p.state, volts))
    if decays:
        assert energies[-1] < 0.01 * initial
        assert np.all(np.diff(energies) <= 1e-15)   # damping never adds energy
    else:
        assert_allclose(energies, initial, rtol=1e-4)


def test_clamp_switch_hands_over_the_slide():
    """A commanded switch from NU to NC ends with the NC clamp stuck and the NU clamp free."""
    p = PiezowormPlant(PlantParameters(), AmplifierParameters(), H, 5.0, 10.0)
    for _ in range(10):
        p.step(5.0, 0.0)
    assert p.clamp_voltage == 0.0
    assert list(p.contact[:2]) == [P.SLIP, P.STUCK]


def test_fast_integrator_matches_reference_through_a_switch():
    """Replay signals with a clamp switch and slip through both integrators: < 1 nm RMS."""
    params = PlantParameters()
    amplifier = AmplifierParameters()
    start = PiezowormPlant(params, amplifier, H, 7.0, 10.0)
    n = 24
    extender = np.concatenate([np.linspace(7.0, 8.0, 6), np.full(6, 8.0),
                               np.linspace(8.0, 6.0, 12)])
    clamp = np.concatenate([np.full(6, 10.0), np.zeros(n - 6)])
    fast, reference = replay(params, amplifier, H, start, extender, clamp)
    assert np.ptp(reference) > 100e-9         # the slide did move
    rms = np.sqrt(np.mean((fast - reference) ** 2))
    assert rms < 1e-9


def test_a_plant_with_known_parameters_reuses_their_tables_on_copies():
    params = dataclasses.replace(PlantParameters(), slide_mass=0.123)   # a key of its own
    before = P._tables.cache_info()
    first = PiezowormPlant(params, AmplifierParameters(), 1e-4)
    second = PiezowormPlant(params, AmplifierParameters(), 1e-4)
    after = P._tables.cache_info()
    assert after.misses == before.misses + 1 and after.hits == before.hits + 1
    assert_allclose(first.phi, P.build_tables(params, 1e-4)['phi'])
    first.phi[:] = 0.0                    # one plant's tables are its own
    assert np.any(second.phi != 0.0)


def test_plant_stepped_alone_matches_the_closed_loop_kernel_to_the_bit():
    """The plant stepped from Python (as the emulator steps it) and in the kernel agree."""
    sim = AxisSimulation(seed=3)
    plant = PiezowormPlant(PlantParameters(), AmplifierParameters(), H)
    plant.state[:], plant.contact[:] = sim.plant.state, sim.plant.contact
    trace = sim.run(sine(20e-6, 1.0, 0.15, sim.sample_rate))   # with clamp switches
    assert trace.switch_count[-1] > 0
    positions = np.empty(len(trace.position))
    for k, (extender, clamp) in enumerate(zip(trace.extender_signal, trace.clamp_signal)):
        positions[k] = plant.slide_position
        plant.step(extender, clamp)
    assert_array_equal(positions, trace.position)
    assert_array_equal(plant.state, sim.plant.state)


@pytest.mark.parametrize('kernel', [
    P.advance_sample, P._resolve, controller_step, hysteresis._output, hysteresis.pi_inverse,
    simulation.closed_loop_kernel, simulation.lab_closed_loop_kernel,
    simulation.stage_closed_loop_kernel], ids=lambda k: k.__name__)
def test_the_per_sample_kernels_are_compiled_without_reference_counting(kernel):
    """
    Each array a reference-counted kernel is handed costs a pair of atomic updates per call.

    They took half of a sample's time; these kernels allocate nothing, so numba need not
    count (a kernel that allocated would fail to compile without it).
    """
    assert kernel.targetoptions.get('_nrt') is False
