"""Iterative learning control by reference adjustment."""

import numpy as np
from piezoworm_ros.core.control.ilc import ReferenceLearning
from piezoworm_ros.core.errors import ParameterError
import pytest
import scipy.signal

pytestmark = pytest.mark.unit


def _lagging_loop(reference, rate):
    """Build a closed loop that lags: 50 Hz first order plus two samples of delay."""
    b, a = scipy.signal.butter(1, 50.0, fs=rate)
    out = scipy.signal.lfilter(b, a, reference)
    return np.concatenate([np.full(2, reference[0]), out[:-2]])


def test_learning_converges_on_a_lagging_loop():
    rate = 1000.0
    t = np.arange(2000) / rate
    profile = 1e-6 * np.sin(2 * np.pi * 2.0 * t) ** 2
    learner = ReferenceLearning(profile, rate, gain=0.5, lead=2, cutoff=100.0)
    errors = []
    for _ in range(8):
        measured = _lagging_loop(learner.reference, rate)
        errors.append(np.sqrt(np.mean((profile - measured) ** 2)))
        learner.update(measured)
    assert all(b < a for a, b in zip(errors, errors[1:4]))
    assert errors[-1] < 0.1 * errors[0]


@pytest.mark.parametrize('kwargs, name', [
    ({'gain': 0.0}, 'gain'), ({'gain': 1.5}, 'gain'), ({'lead': -1}, 'lead'),
    ({'lead': 1.5}, 'lead'), ({'cutoff': 600.0}, 'cutoff'),
    ({'cutoff': float('nan')}, 'cutoff'),
])
def test_bad_settings_are_refused(kwargs, name):
    with pytest.raises(ParameterError, match=name):
        ReferenceLearning(np.zeros(100), 1000.0, **kwargs)


def test_measured_must_match_the_profile():
    learner = ReferenceLearning(np.zeros(100), 1000.0)
    with pytest.raises(ParameterError, match='measured'):
        learner.update(np.zeros(99))
    with pytest.raises(ParameterError, match='measured'):
        learner.update(np.full(100, np.nan))


@pytest.mark.parametrize('memory, learns_the_event', [(1, True), (3, False)])
def test_memory_learns_only_what_repeats(memory, learns_the_event):
    """An error that shows in one pass only is learnt by the plain law, not by the median."""
    rate = 1000.0
    profile = np.zeros(400)
    event = np.zeros_like(profile)
    event[200:210] = 50e-9   # one pass' burst, e.g. a change-over a sample late
    learner = ReferenceLearning(profile, rate, gain=0.5, lead=0, cutoff=100.0, memory=memory)
    learner.update(profile)          # clean pass
    learner.update(profile)          # clean pass
    learner.update(profile - event)  # the event: error +50 nm for 10 ms
    learnt = float(np.max(np.abs(learner.correction)))
    if learns_the_event:
        assert learnt > 5e-9
    else:
        assert learnt == 0.0


def test_memory_must_be_a_whole_number():
    with pytest.raises(ParameterError, match='memory'):
        ReferenceLearning(np.zeros(100), 1000.0, memory=0)
    with pytest.raises(ParameterError, match='memory'):
        ReferenceLearning(np.zeros(100), 1000.0, memory=2.5)
