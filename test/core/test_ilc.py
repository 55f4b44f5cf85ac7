"""Iterative learning control by reference adjustment."""

import numpy as np
import pytest
import scipy.signal

from piezoworm_ros.core.errors import ParameterError
from piezoworm_ros.core.ilc import ReferenceLearning

pytestmark = pytest.mark.unit


def _lagging_loop(reference, rate):
    """A closed loop that lags: 50 Hz first order plus two samples of delay."""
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
    (dict(gain=0.0), 'gain'), (dict(gain=1.5), 'gain'), (dict(lead=-1), 'lead'),
    (dict(lead=1.5), 'lead'), (dict(cutoff=600.0), 'cutoff'),
    (dict(cutoff=float('nan')), 'cutoff'),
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
