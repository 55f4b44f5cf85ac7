"""core.errors: the shared finite-number check raises the caller's error class."""
import math

import numpy as np
from piezoworm_ros.core.errors import BackendError, finite_float, ParameterError
from piezoworm_ros.core.planning.planner import PlanningError
import pytest

pytestmark = pytest.mark.unit


@pytest.mark.parametrize('value, expected', [(1, 1.0), (2.5, 2.5), (np.float32(0.5), 0.5),
                                             ('3e-6', 3e-6)])
def test_finite_values_come_back_as_floats(value, expected):
    out = finite_float('x', value)
    assert isinstance(out, float) and out == expected


@pytest.mark.parametrize('value, words', [(math.nan, 'must be finite'),
                                          (-math.inf, 'must be finite'),
                                          (True, 'must be a number'),
                                          (None, 'must be a number'),
                                          ('fast', 'must be a number')])
@pytest.mark.parametrize('error', [ParameterError, PlanningError, BackendError])
def test_bad_values_raise_the_given_error_naming_the_value(value, words, error):
    with pytest.raises(error, match=f'max_velocity {words}'):
        finite_float('max_velocity', value, error)
