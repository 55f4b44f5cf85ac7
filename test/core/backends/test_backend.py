"""
The backend interface and the simulated backend.

Lifecycle, encoder model, one plant sample per write, batched samples (the compiled fast
path equals the generic one).
"""
import math

import numpy as np
from numpy.testing import assert_allclose
from piezoworm_ros.core.backends.base import (ACTIVE, AxisBackend, BackendStatus, HookResult,
                                              INACTIVE, load_backend, Reading,
                                              STATUS_INDEX_LATCHED, STATUS_WATCHDOG_TRIPPED,
                                              UNCONFIGURED)
from piezoworm_ros.core.backends.sample_batch import run_samples_per_sample
from piezoworm_ros.core.backends.sim import SimulatedBackend
from piezoworm_ros.core.control.controller import CompositeController
from piezoworm_ros.core.errors import BackendError
from piezoworm_ros.core.model.params import AxisParameters
import pytest

pytestmark = pytest.mark.unit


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
        return [b.read(i * params.sample_time).position for i in range(200)]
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
    assert b.last_clamp_signal == 0.0


def _step_reference(params, n):
    """Build a 30 um step and back: the controller switches clamps (the plant's events)."""
    ref = np.zeros(n)
    ref[n // 5:3 * n // 5] = 30e-6
    return ref


def _run_in_pieces(backend, run, params, references, limit=math.inf, piece=37):
    """Run ``references`` through ``run`` in pieces; the readings' sum and the stops."""
    controller = CompositeController(params.regulator, params.supervisor, params.sample_time)
    total, done, stops = 0.0, 0, []
    while done < references.size:
        chunk = references[done:done + piece]
        res = run(backend, done * params.sample_time, params.sample_time, chunk,
                  controller.state, controller.params, limit)
        assert res.error is None
        total += res.reading_sum
        done += res.completed
        if res.limit_exceeded:
            stops.append((done, res.last_reading))
    return total, stops, controller


def test_compiled_run_samples_equals_read_and_write_per_sample(params):
    """The simulated backend's compiled batch is the generic read/controller/write loop."""
    refs = _step_reference(params, 9000)   # crosses two noise blocks
    fast, slow = SimulatedBackend(params, seed=3), SimulatedBackend(params, seed=3)
    fast.activate()
    slow.activate()
    sum_fast, _, c_fast = _run_in_pieces(fast, SimulatedBackend.run_samples, params, refs)
    sum_slow, _, c_slow = _run_in_pieces(slow, run_samples_per_sample, params, refs)
    assert c_slow.switch_count >= 2                    # the run exercised clamp switches
    assert sum_fast == pytest.approx(sum_slow, rel=1e-12)
    assert_allclose(fast.plant.state, slow.plant.state, rtol=1e-12, atol=1e-15)
    assert_allclose(c_fast.state, c_slow.state, rtol=1e-12, atol=1e-15)
    assert fast.read(0.0) == slow.read(0.0)            # same place in the noise stream
    assert fast.clamp_voltage() == pytest.approx(slow.clamp_voltage())


@pytest.mark.parametrize('run', [SimulatedBackend.run_samples, run_samples_per_sample],
                         ids=['compiled', 'per-sample'])
def test_run_samples_stops_after_the_sample_over_the_error_limit(params, run):
    refs = _step_reference(params, 2000)
    b = SimulatedBackend(params, seed=1)
    b.activate()
    _, stops, _ = _run_in_pieces(b, run, params, refs, limit=10e-6)
    # the step is the first sample 30 um away: the run stops right after it, then again
    # after every following sample still over the limit
    first, reading = stops[0]
    assert first == refs.size // 5 + 1
    assert abs(refs[first - 1] - reading) > 10e-6


@pytest.mark.parametrize('run', [SimulatedBackend.run_samples, run_samples_per_sample],
                         ids=['compiled', 'per-sample'])
def test_run_samples_returns_a_backend_error(params, run):
    b = SimulatedBackend(params)
    b.activate()
    b.inject_error('encoder cable')
    c = CompositeController(params.regulator, params.supervisor, params.sample_time)
    res = run(b, 0.0, params.sample_time, np.zeros(5), c.state, c.params, math.inf)
    assert res.completed == 0 and not res.limit_exceeded
    assert isinstance(res.error, BackendError) and 'encoder cable' in str(res.error)
    b.deactivate()
    res = run(b, 0.0, params.sample_time, np.zeros(5), c.state, c.params, math.inf)
    assert res.completed == 0 and 'not active' in str(res.error)


class _Recorder(AxisBackend):
    """A minimal driver: only the base interface, its own dict settings."""

    def __init__(self, configure_result=None):
        super().__init__()
        self.configure_result = configure_result
        self.calls = []

    def _on_configure(self, settings, sample_rate):
        self.calls.append(('configure', settings, sample_rate))
        return self.configure_result or HookResult.success()

    def _read(self, t):
        return Reading(1e-6 * t, STATUS_INDEX_LATCHED)

    def _write(self, t, extender_signal, clamp_signal):
        self.calls.append(('write', t, extender_signal, clamp_signal))


def test_a_driver_implements_only_io_with_explicit_hook_results():
    b = _Recorder()
    b.configure({'port': 'loopback'}, 10_000.0)
    b.activate()
    assert b.read(2.0) == Reading(2e-6, STATUS_INDEX_LATCHED)
    assert math.isnan(b.read(0.0).clamp_voltage)   # not measured by this driver
    b.write(0.0, 5.0, 10.0)
    assert b.last_clamp_signal == 10.0 and b.last_extender_signal == 5.0
    b.deactivate()
    assert b.last_clamp_signal == 0.0              # the fail-safe
    b.cleanup()
    assert b.lifecycle_state == UNCONFIGURED
    assert b.calls[0] == ('configure', {'port': 'loopback'}, 10_000.0)
    refused = _Recorder(HookResult.failure('no answer from the device'))
    with pytest.raises(BackendError, match='configure: no answer from the device'):
        refused.configure({})
    assert refused.lifecycle_state == UNCONFIGURED
    with pytest.raises(BackendError, match='expected dict'):
        _Recorder().configure(AxisParameters())
    with pytest.raises(BackendError, match='not a live setting'):
        b.apply_setting('port', 'x')


def test_the_generic_batch_path_faults_on_a_reading_with_a_fault_bit(params):
    class Faulty(_Recorder):

        def _read(self, t):
            if t > 2.5e-4:
                self._status = BackendStatus.error('watchdog tripped')
                return Reading(0.0, STATUS_WATCHDOG_TRIPPED)
            return Reading(0.0)
    b = Faulty()
    b.configure({})
    b.activate()
    c = CompositeController(params.regulator, params.supervisor, params.sample_time)
    record = np.zeros((5, 10))
    res = run_samples_per_sample(b, 0.0, 1e-4, np.zeros(10), c.state, c.params, math.inf,
                                 record)
    assert res.completed == 3 and 'watchdog tripped' in str(res.error)
    assert np.isnan(record[3, :3]).all()           # unmeasured clamp voltage stays nan
    assert [call[0] for call in b.calls].count('write') == 3


def test_the_base_module_is_light_and_the_registry_finds_the_sim(run_python):
    out = run_python(
        'import sys\n'
        'import piezoworm_ros.core.backends.base as b\n'
        'heavy = [m for m in ("numpy", "numba", "rclpy") if m in sys.modules]\n'
        'print(heavy, b.backend_names(), b.load_backend("sim").__name__)\n')
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith('[] ')                 # no heavy import for a driver
    assert "'sim'" in out.stdout and out.stdout.strip().endswith('SimulatedBackend')
    with pytest.raises(BackendError, match=r"unknown backend 'nope' \(available: .*sim"):
        load_backend('nope')
