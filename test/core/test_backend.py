"""SimulatedBackend: lifecycle, encoder model, one plant sample per write."""
import math

import pytest

from piezoworm_ros.core.backend import (ACTIVE, INACTIVE, UNCONFIGURED, AxisBackend,
                                        BackendStatus, SimulatedBackend)
from piezoworm_ros.core.errors import BackendError
from piezoworm_ros.core.params import AxisParameters


@pytest.fixture(scope='module')
def params():
    return AxisParameters()


def test_lifecycle_order_is_enforced(params):
    b = SimulatedBackend(seed=1)
    assert b.lifecycle_state == UNCONFIGURED
    with pytest.raises(BackendError, match='read: backend is unconfigured'):
        b.read(0.0)
    with pytest.raises(BackendError, match='activate'):
        b.activate()
    b.configure(params)
    assert b.lifecycle_state == INACTIVE
    with pytest.raises(BackendError, match='write: backend is inactive'):
        b.write(0.0, 5.0, 10.0)
    with pytest.raises(BackendError, match='deactivate'):
        b.deactivate()
    b.activate()
    assert b.lifecycle_state == ACTIVE
    with pytest.raises(BackendError, match='configure: backend is active'):
        b.configure(params)
    with pytest.raises(BackendError, match='activate'):
        b.activate()
    b.read(0.0)
    b.write(0.0, 5.0, 10.0)
    b.deactivate()
    assert b.lifecycle_state == INACTIVE
    b.configure(params)   # reconfigure while inactive is allowed


def test_configure_refuses_non_parameters():
    with pytest.raises(BackendError, match='expected AxisParameters'):
        SimulatedBackend().configure({'sample_rate': 1.0})


def test_abstract_interface():
    with pytest.raises(TypeError):
        AxisBackend()
    assert BackendStatus().ok and str(BackendStatus()) == 'ok'
    err = BackendStatus.error('link down')
    assert not err.ok and err.reason == 'link down' and 'link down' in str(err)


def test_encoder_is_quantised_and_seeded(params):
    def readings(seed):
        b = SimulatedBackend(params, seed=seed, initial_position=1.234567e-6)
        b.activate()
        return [b.read(i * params.sample_time) for i in range(200)]
    a, b, c = readings(3), readings(3), readings(4)
    res = params.encoder.resolution
    assert a == b
    assert all(abs(x / res - round(x / res)) < 1e-6 for x in a)
    assert all(abs(x - 1.234567e-6) <= 5 * params.encoder.noise_std + res for x in a)
    if params.encoder.noise_std > res / 4:
        assert a != c


def test_each_write_advances_one_sample_and_load_moves_the_slide(params):
    b = SimulatedBackend(params, seed=0)
    b.activate()
    x0 = b.true_position
    for i in range(50):          # hold on the NU clamp: the slide stays
        b.write(i * params.sample_time, 5.0, 10.0)
    assert abs(b.true_position - x0) < 1e-9
    b.set_load_force(15.0)       # more than the clamps hold (about 9.6 N)
    for i in range(50):
        b.write(i * params.sample_time, 5.0, 0.0)
    assert b.true_position > x0 + 1e-6
    with pytest.raises(BackendError, match='finite'):
        b.set_load_force(math.nan)


def test_injected_error_and_clear(params):
    b = SimulatedBackend(params)
    b.activate()
    b.inject_error('encoder cable')
    assert not b.status.ok and 'encoder cable' in b.status.reason
    with pytest.raises(BackendError, match='encoder cable'):
        b.read(0.0)
    assert b.clear_error().ok
    b.read(0.0)


def test_deactivate_leaves_the_fail_safe_clamp_signal(params):
    b = SimulatedBackend(params)
    b.activate()
    b.write(0.0, 5.0, 10.0)
    b.deactivate()
    assert AxisBackend.clamp_voltage(b) == 0.0
