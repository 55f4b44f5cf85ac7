"""Composite controller: eq. 10 difference equation, eq. 8 switching and its hysteresis."""

import dataclasses

import numpy as np
from numpy.testing import assert_allclose
from piezoworm_ros.core.control.controller import CompositeController, improved_parameters
from piezoworm_ros.core.model.params import (AxisParameters, RegulatorParameters,
                                             SupervisorParameters)
import pytest

pytestmark = pytest.mark.unit

UM = 1e-6


def test_regulator_is_eq10_while_inside_the_limits():
    """Small errors: the output is the printed difference equation, sign +1 on NU."""
    c = CompositeController()
    reg = RegulatorParameters()
    errors = np.array([0.0, 0.05, 0.02, -0.03, 0.01, 0.0]) * UM
    u = [5.0, 5.0]
    e = [0.0, 0.0]
    for err in errors:
        expected = (-reg.denominator_1 * u[-1] - reg.denominator_2 * u[-2]
                    + reg.gain * (err + reg.numerator_1 * e[-1] + reg.numerator_2 * e[-2]))
        got, clamp = c.step(err, 0.0)
        assert_allclose(got, expected, rtol=1e-12)
        assert clamp == 10.0
        u.append(got)
        e.append(err)
    assert c.switch_count == 0


def test_nc_regulator_is_the_negative():
    c_nu = CompositeController()
    c_nc = CompositeController(supervisor=SupervisorParameters(start_on_nu=False))
    for err in (0.05 * UM, 0.02 * UM):
        u_nu, _ = c_nu.step(err, 0.0)
        u_nc, clamp = c_nc.step(err, 0.0)
        assert_allclose(u_nu - 5.0, -(u_nc - 5.0), rtol=1e-12)
        assert clamp == 0.0


def test_supervisor_switches_at_the_upper_limit_and_widens_it():
    """A steady positive error drives the extender to 8 V; then eq. 8 switches to NC."""
    c = CompositeController()
    history = []
    while c.switch_count == 0 and len(history) < 500:
        u, clamp = c.step(0.3 * UM, 0.0)
        history.append((u, clamp))
    assert c.switch_count == 1
    u_before, clamp_before = history[-2]
    assert u_before == pytest.approx(8.0)         # saturated at u_UL
    assert clamp_before == 10.0
    assert history[-1][1] == 0.0                  # clamp signal now selects NC
    assert not c.nu_engaged
    # widened upper limit (10 V) until the signal comes back below 8 - 1 = 7 V
    assert c.state[5] == pytest.approx(10.0)
    for _ in range(5):                            # positive error on NC: u falls, no chatter
        u, _ = c.step(0.3 * UM, 0.0)
    assert c.switch_count == 1 and u < u_before


def test_hysteresis_blocks_an_immediate_switch_back():
    """Right after a switch at 8 V an error glitch of the other sign must not switch back."""
    c = CompositeController()
    while c.switch_count == 0:
        c.step(0.3 * UM, 0.0)
    # glitch: the error changes sign for a few samples (e * s > 0 with s = -1 needs e < 0)
    for _ in range(3):
        c.step(-0.05 * UM, 0.0)
    assert c.switch_count == 1
    # without the widening (limit kept at 8 V) the same sequence would switch back
    narrow = CompositeController(supervisor=SupervisorParameters(widened_upper=8.0))
    while narrow.switch_count == 0:
        narrow.step(0.3 * UM, 0.0)
    for _ in range(3):
        narrow.step(-0.05 * UM, 0.0)
    assert narrow.switch_count == 2


def test_widened_limit_is_restored_past_the_margin():
    c = CompositeController()
    while c.switch_count == 0:
        c.step(0.3 * UM, 0.0)
    upper = []
    for _ in range(40):
        c.step(0.3 * UM, 0.0)             # on NC a positive error lowers the signal
        upper.append((c.extender_signal, c.state[5]))
    restored = [u_ul for u, u_ul in upper if u < 6.9]
    assert restored and all(u_ul == pytest.approx(8.0) for u_ul in restored[1:])


def test_outputs_stay_within_the_signal_range():
    c = CompositeController()
    rng = np.random.default_rng(1)
    for err in rng.normal(0.0, 5.0, 2000) * UM:
        u, clamp = c.step(err, 0.0)
        assert 0.0 <= u <= 10.0
        assert clamp in (0.0, 10.0)


def test_freeze_holds_and_resume_keeps_the_holding_clamp():
    c = CompositeController()
    c.step(0.1 * UM, 0.0)
    held = c.extender_signal
    c.freeze(clamp_signal=0.0)
    for _ in range(5):
        u, clamp = c.step(1.0 * UM, 0.0)
        assert (u, clamp) == (held, 0.0)
    c.resume(0.0, 0.0)
    assert not c.frozen and not c.nu_engaged
    u, clamp = c.step(0.0, 0.0)
    assert clamp == 0.0 and u == pytest.approx(held, abs=1e-12)


def test_improved_controller_feeds_forward_a_ramp():
    """With feedforward a slow ramp needs almost no error: u follows r / g0 at once."""
    params = improved_parameters(AxisParameters())
    assert params.regulator.feedforward_gain == pytest.approx(1 / 0.656e-6, rel=1e-2)
    c = CompositeController(params.regulator, params.supervisor, params.sample_time)
    c.step(0.0, 0.0)
    u, _ = c.step(1e-9, 1e-9)                    # reference moved 1 nm, error zero
    assert_allclose(u - 5.0, 1e-9 * params.regulator.feedforward_gain, rtol=1e-9)
    # a step (faster than feedforward_max_speed) gets no feedforward
    d = CompositeController(params.regulator, params.supervisor, params.sample_time)
    d.step(0.0, 0.0)
    u, _ = d.step(1e-6, 1e-6)
    assert u == pytest.approx(5.0)


def test_switch_hold_freezes_the_extender_through_the_changeover():
    params = improved_parameters(AxisParameters())
    hold = int(np.ceil(params.supervisor.switch_hold_time / params.sample_time - 1e-9))
    assert hold == 4
    c = CompositeController(params.regulator, params.supervisor, params.sample_time)
    while c.switch_count == 0:
        u_at_switch, _ = c.step(0.3 * UM, 0.0)
    for _ in range(hold):
        u, _ = c.step(0.3 * UM, 0.0)
        assert u == u_at_switch
    u, _ = c.step(0.3 * UM, 0.0)
    assert u < u_at_switch


def test_reset_restores_startup():
    c = CompositeController()
    for _ in range(30):
        c.step(0.3 * UM, 0.0)
    c.reset()
    assert c.extender_signal == 5.0 and c.nu_engaged and c.switch_count == 0


@pytest.mark.parametrize('frozen', [False, True])
def test_take_over_continues_the_signals_without_a_jump(frozen):
    old = CompositeController()
    for k in range(400):                      # a ramp far enough to switch clamps
        old.step(k * 0.05 * UM, 0.0)
    assert old.switch_count >= 1
    if frozen:
        old.freeze()
    gentler = dataclasses.replace(RegulatorParameters(), gain=0.5 * RegulatorParameters().gain)
    new = CompositeController(gentler, SupervisorParameters())
    new.take_over(old, reference=1.0 * UM, measured=1.0 * UM)
    assert (new.extender_signal, new.clamp_signal) == (old.extender_signal, old.clamp_signal)
    assert new.switch_count == old.switch_count and new.frozen == frozen
    u, clamp = new.step(1.0 * UM, 1.0 * UM)  # at rest on the reference: no kick
    assert u == pytest.approx(old.extender_signal, abs=1e-12) and clamp == old.clamp_signal
