"""The lab model's effects, each off (today's model) and on (the property it claims)."""

import dataclasses
import math

import numpy as np
from numpy.testing import assert_allclose
from piezoworm_ros.core.control.controller import CompositeController, switching_aware_parameters
from piezoworm_ros.core.control.metrics import (peak_errors_at_and_between_switches, rms,
                                                step_metrics, tracking_error)
from piezoworm_ros.core.errors import ParameterError
from piezoworm_ros.core.model.hysteresis import pi_apply, pi_inverse, pi_vectors, pi_weights
from piezoworm_ros.core.model.lab_model import (BandLimitedDisturbance, glitch_force,
                                                glitch_vector, lab_parameters, model_parameters)
from piezoworm_ros.core.model.params import (AxisParameters, CouplingParameters,
                                             DisturbanceParameters, GlitchParameters,
                                             HysteresisParameters)
from piezoworm_ros.core.model.plant import PiezowormPlant
from piezoworm_ros.core.planning.paper_profiles import regime_profile, sine, step
from piezoworm_ros.core.simulation import (AxisSimulation, closed_loop_kernel, stage_coupling,
                                           StageSimulation)
import pytest
import scipy.signal

pytestmark = pytest.mark.unit

# Each effect switched off by its amplitude, with its other parameters moved away from the
# defaults, so that "off" is shown to mean off whatever the rest says.
OFF_EFFECTS = {
    'disturbance': DisturbanceParameters(force_rms=0.0, displacement_rms=0.0,
                                         center_frequency=7.0, bandwidth=3.0),
    'hysteresis': HysteresisParameters(width=0.0, operators=3),
    'glitch': GlitchParameters(nu_preload_force=0.0, nc_preload_force=0.0),
    'coupling': CouplingParameters(non_orthogonality=0.0),
}


def _today(params, reference, seed):
    """Return the ideal model as it was: closed_loop_kernel on the plant and controller."""
    sup = params.supervisor
    controller = CompositeController(params.regulator, sup, params.sample_time)
    plant = PiezowormPlant(params.plant, params.amplifier, params.sample_time,
                           extender_signal=sup.initial_extender_signal)
    noise = np.random.default_rng(seed).normal(0.0, 1.0, reference.size) \
        * params.encoder.noise_std
    out = [np.empty(reference.size) for _ in range(7)]
    closed_loop_kernel(plant.state, plant.contact, plant.scalars, plant.phi, plant.g1b,
                       plant.g2b, plant.fq, plant.fu, plant.work, controller.state,
                       controller.params, params.encoder.resolution, reference, noise,
                       np.zeros(reference.size), np.inf, *out)
    return out[0], out[1], out[3]


@pytest.mark.parametrize('group', sorted(OFF_EFFECTS))
def test_each_effect_off_reproduces_the_ideal_model(group):
    params = dataclasses.replace(AxisParameters(), **{group: OFF_EFFECTS[group]})
    reference = sine(20e-6, 1.0, 0.15, params.sample_rate)   # with clamp switches
    position, measured, extender = _today(params, reference, seed=5)
    trace = AxisSimulation(params, seed=5).run(reference)
    assert trace.switch_count[-1] > 0
    assert_allclose(trace.position, position, rtol=0, atol=1e-12)
    assert_allclose(trace.measured, measured, rtol=0, atol=1e-12)
    assert_allclose(trace.extender_signal, extender, rtol=0, atol=1e-12)


def test_uncoupled_stage_is_two_independent_axes():
    params = dataclasses.replace(AxisParameters(), coupling=OFF_EFFECTS['coupling'])
    t, x, y = regime_profile('nm', params.sample_rate)
    trace_x, trace_y = StageSimulation(params, params, seed=2).run(x, y)
    alone = StageSimulation(params, params, seed=2)
    assert_allclose(trace_x.position, alone.x.run(x).position, rtol=0, atol=1e-12)
    assert_allclose(trace_y.position, alone.y.run(y).position, rtol=0, atol=1e-12)


# ------------------------------------------------------------------------ hysteresis

@pytest.mark.parametrize('width, operators', [(0.12, 8), (0.05, 3), (0.2, 16)])
def test_hysteresis_major_loop_has_its_width_span_and_branches(width, operators):
    span = 10.0
    k, plays = pi_vectors(width, operators, span, initial_signal=span / 2)
    up_down = np.concatenate([np.linspace(5.0, 0.0, 501), np.linspace(0.0, 10.0, 1001),
                              np.linspace(10.0, 0.0, 1001)])
    y = np.array([pi_apply(k, plays, u) for u in up_down])
    ascending, descending = y[501:1502], y[1502:]
    u = np.linspace(0.0, 10.0, 1001)
    # width at mid-input and the full stroke kept
    assert descending[500] - ascending[500] == pytest.approx(width * span, abs=1e-12)
    assert ascending[-1] - ascending[0] == pytest.approx(span, abs=1e-12)
    assert ascending[0] == pytest.approx(0.0, abs=1e-12)
    # ascending branch from the bottom, term by term: w0 u + w sum max(r_i, u - r_i) + c
    w0, w = pi_weights(width, operators)
    r = np.arange(1, operators + 1) / operators * span / 4
    offset = k[3]
    formula = w0 * u + w * np.maximum(r[None, :], u[:, None] - r[None, :]).sum(axis=1) + offset
    assert_allclose(ascending, formula, rtol=0, atol=1e-12)
    # small-signal gain is w0 (no play moves for a reversal below the smallest threshold)
    assert (y[1] - y[0]) / (up_down[1] - up_down[0]) == pytest.approx(w0)


def test_hysteresis_starts_at_its_input_and_off_is_the_identity():
    k, plays = pi_vectors(0.12, 8, 10.0, initial_signal=3.7)
    assert pi_apply(k, plays, 3.7) == pytest.approx(3.7, abs=1e-12)
    k0, plays0 = pi_vectors(0.0, 8, 10.0, initial_signal=3.7)
    assert pi_apply(k0, plays0, 1.234) == 1.234


def test_inverse_hysteresis_is_exact():
    rng = np.random.default_rng(0)
    k, plant_plays = pi_vectors(0.12, 8, 10.0, initial_signal=5.0)
    model_plays = plant_plays.copy()
    u_prev = 5.0
    targets = 5.0 + np.cumsum(rng.normal(0.0, 0.3, 400)).clip(-4.0, 4.0)
    for target in targets:
        u = pi_inverse(k, model_plays, u_prev, target)
        assert pi_apply(k, plant_plays, u) == pytest.approx(target, abs=1e-10)
        u_prev = u
    assert_allclose(model_plays, plant_plays, rtol=0, atol=1e-12)


def test_hysteresis_parameters_are_checked():
    with pytest.raises(ParameterError, match='hysteresis.operators'):
        HysteresisParameters(width=0.1, operators=2.5)
    with pytest.raises(ParameterError, match='hysteresis.width'):
        HysteresisParameters(width=0.5)


def test_controller_inverse_makes_the_hysteretic_plant_see_the_linear_signal():
    """Same errors in: the plant's hysteresis undoes the controller's inverse exactly."""
    params = AxisParameters()
    linear = CompositeController(params.regulator, params.supervisor, params.sample_time)
    regulator = dataclasses.replace(params.regulator, inverse_hysteresis_width=0.12)
    inverted = CompositeController(regulator, params.supervisor, params.sample_time)
    k, plays = pi_vectors(0.12, 8, 10.0, params.supervisor.initial_extender_signal)
    rng = np.random.default_rng(1)
    for i in range(300):
        reference = 2e-6 * math.sin(2 * math.pi * i / 150)
        measured = reference + rng.normal(0.0, 20e-9)
        u_linear, _ = linear.step(reference, measured)
        u_command, _ = inverted.step(reference, measured)
        assert pi_apply(k, plays, u_command) == pytest.approx(u_linear, abs=1e-9)


# ----------------------------------------------------------------------- disturbance

def test_disturbance_has_its_rms_and_band():
    params = DisturbanceParameters(displacement_rms=5e-9, center_frequency=50.0,
                                   bandwidth=40.0)
    rate = 2000.0
    gen = BandLimitedDisturbance(params, rate, np.random.default_rng(3), 5e-9)
    x = gen.sample(400_000)
    assert rms(x) == pytest.approx(5e-9, rel=0.03)
    f, psd = scipy.signal.welch(x, fs=rate, nperseg=8192)
    peak = f[np.argmax(psd)]
    assert 30.0 <= peak <= 70.0
    in_band = psd[(f > 30.0) & (f < 70.0)].mean()
    # a second-order band-pass: a decade outside the band it is at least 20 dB down
    assert psd[(f > 480.0) & (f < 520.0)].mean() < 0.01 * in_band
    assert psd[(f > 2.0) & (f < 4.0)].mean() < 0.03 * in_band


def test_disturbance_stream_continues_across_calls():
    params = DisturbanceParameters(force_rms=1.0)
    whole = BandLimitedDisturbance(params, 1e4, np.random.default_rng(4), 1.0).sample(3000)
    parts = BandLimitedDisturbance(params, 1e4, np.random.default_rng(4), 1.0)
    assert_allclose(np.concatenate([parts.sample(1000), parts.sample(2000)]), whole,
                    rtol=0, atol=1e-12)


def test_disturbance_band_must_fit():
    with pytest.raises(ParameterError, match='disturbance.bandwidth'):
        DisturbanceParameters(center_frequency=10.0, bandwidth=25.0)
    with pytest.raises(ParameterError, match='Nyquist'):
        BandLimitedDisturbance(DisturbanceParameters(center_frequency=1900.0,
                                                     bandwidth=1000.0),
                               3000.0, np.random.default_rng(0), 1.0)


# --------------------------------------------------------------------------- glitch

def test_glitch_force_follows_the_grip_fraction():
    params = AxisParameters()
    plant = params.plant
    g = glitch_vector(GlitchParameters(nu_preload_force=16.0, nc_preload_force=-11.0),
                      plant, params.amplifier)
    full = plant.nu_capacity(200.0)
    for v in (0.0, 20.0, 180.0, 200.0):
        nu = plant.nu_capacity(v) / full
        nc = plant.nc_capacity(v) / plant.nc_capacity(0.0)
        expected = 16.0 * 4 * nu * (1 - nu) - 11.0 * 4 * nc * (1 - nc)
        assert glitch_force(g, v) == pytest.approx(expected, abs=1e-12)
    # half grip of the NU clamp: its full preload push (the NC clamp is then past half)
    v_half_nu = plant.nu_threshold_voltage + 0.5 * full / plant.nu_friction_slope
    nc_grip = plant.nc_capacity(v_half_nu) / plant.nc_capacity(0.0)
    assert glitch_force(g, v_half_nu) == pytest.approx(
        16.0 - 11.0 * 4 * nc_grip * (1 - nc_grip), abs=1e-9)
    off = glitch_vector(GlitchParameters(), plant, params.amplifier)
    assert glitch_force(off, 100.0) == 0.0


def _open_loop_switch(nu_preload, nc_preload):
    """Slide position through one NU -> NC change-over with the extender held (m)."""
    params = AxisParameters()
    g = glitch_vector(GlitchParameters(nu_preload_force=nu_preload,
                                       nc_preload_force=nc_preload),
                      params.plant, params.amplifier)
    plant = PiezowormPlant(params.plant, params.amplifier, params.sample_time)
    position = []
    for i in range(40):
        clamp = 10.0 if i < 5 else 0.0
        plant.step(5.0, clamp, glitch_force(g, plant.clamp_voltage))
        position.append(plant.slide_position)
    return np.array(position)


def test_glitch_size_is_linear_in_the_preload_and_pushes_its_way():
    """Open loop, the extender held: the change-over moves the slide by the glitch only."""
    still = _open_loop_switch(0.0, 0.0)
    assert_allclose(still, still[0], rtol=0, atol=1e-15)
    small = _open_loop_switch(0.5, 0.0) - still
    double = _open_loop_switch(1.0, 0.0) - still
    assert np.max(np.abs(small)) > 1e-9
    # linear up to the stick/slip events, whose instants move a little with the force
    assert_allclose(double, 2.0 * small, rtol=0, atol=0.03 * np.max(np.abs(double)))
    assert small[np.argmax(np.abs(small))] > 0.0, 'a positive preload pushes the slide +x'
    reverse = _open_loop_switch(0.0, -0.5) - still
    assert reverse[np.argmax(np.abs(reverse))] < 0.0


# ------------------------------------------------------------------------- coupling

def _y_deviation(angle):
    params_y = dataclasses.replace(AxisParameters(),
                                   coupling=CouplingParameters(non_orthogonality=angle))
    params_x = dataclasses.replace(AxisParameters(), encoder=dataclasses.replace(
        AxisParameters().encoder, noise_std=0.0))
    params_y = dataclasses.replace(params_y, encoder=params_x.encoder)
    stage = StageSimulation(params_x, params_y, seed=0)
    t, x, _ = regime_profile('um', params_x.sample_rate)
    n = 3000
    trace_x, trace_y = stage.run(x[:n], np.zeros(n))
    return trace_y.position


def test_coupling_is_symmetric_and_odd_in_the_angle():
    assert stage_coupling(dataclasses.replace(AxisParameters(), coupling=CouplingParameters(
        non_orthogonality=0.01))) == pytest.approx(0.685 * math.sin(0.01))
    still = _y_deviation(0.0)
    plus, minus = _y_deviation(0.02) - still, _y_deviation(-0.02) - still
    assert np.max(np.abs(plus)) > 0.1e-9, "the lower axis' motion pushes the upper one"
    assert_allclose(plus, -minus, rtol=0, atol=0.05 * np.max(np.abs(plus)) + 1e-12)


# ---------------------------------------------------------------------- calibration

def test_models_and_switching_aware_parameters():
    assert model_parameters('ideal') == AxisParameters()
    lab = model_parameters('lab')
    assert lab == lab_parameters()
    for group in AxisParameters.LAB_GROUPS:
        assert getattr(lab, group) != getattr(AxisParameters(), group), group
    with pytest.raises(ParameterError, match='model'):
        model_parameters('real')
    aware = switching_aware_parameters(lab)
    assert aware.regulator.inverse_hysteresis_width > 0.0
    assert aware.regulator.feedforward_gain > 0.0
    assert AxisParameters.from_flat(aware.to_flat()) == aware


def test_lab_calibration_short_run_is_within_25_percent_of_the_paper():
    """The paper's controller on ``lab``: the sine's errors and the nm-regime RMS."""
    params = lab_parameters()
    trace = AxisSimulation(params, seed=0).run(sine(20e-6, 1.0, 0.6, params.sample_rate))
    at, between = peak_errors_at_and_between_switches(trace.time, trace.error,
                                                      trace.switch_count, 0.01)
    assert at == pytest.approx(500e-9, rel=0.25)
    assert between == pytest.approx(200e-9, rel=0.25)
    _, x, y = regime_profile('nm', params.sample_rate)
    tx, ty = StageSimulation(params, params, seed=0).run(x, y)
    assert rms(tracking_error(tx.error, ty.error)) == pytest.approx(8e-9, rel=0.25)
    # the encoder floor at rest: the slow disturbance needs seconds to show its spread
    rest = AxisSimulation(params, seed=0).run(np.zeros(int(10 * params.sample_rate)))
    assert 3.0 * np.std(rest.measured - rest.position) == pytest.approx(20e-9, rel=0.25)


def test_lab_calibration_1um_step_settles_in_about_10_ms():
    params = dataclasses.replace(lab_parameters(), supervisor=dataclasses.replace(
        lab_parameters().supervisor, initial_extender_signal=4.0))
    settle, overshoot = [], []
    for seed in range(5):
        trace = AxisSimulation(params, seed=seed).run(step(1e-6, 0.1, params.sample_rate,
                                                           delay=0.01))
        m = step_metrics(trace.time, trace.position, 1e-6, step_time=0.01,
                         start_position=0.0)
        settle.append(m.settle_time_s)
        overshoot.append(m.overshoot_m)
    assert np.median(settle) == pytest.approx(10e-3, rel=0.25)
    assert np.median(overshoot) < 20e-9   # the paper: none; the ideal model has 9 nm
