"""The stream recorder: unrun samples held, unmeasured clamp voltages modelled, all streamed."""
import math
from types import SimpleNamespace

import numpy as np
from piezoworm_ros.core.axis.interface import MODE_FAULT
from piezoworm_ros.core.axis.recorder import StreamRecorder
from piezoworm_ros.core.axis.sample_stream import SampleRing
from piezoworm_ros.core.model.params import AxisParameters
from piezoworm_ros.core.simulation import CLAMP_NC, CLAMP_NU
import pytest

pytestmark = pytest.mark.unit


def test_a_batch_cut_by_a_fault_is_streamed_whole_with_the_held_outputs():
    params = AxisParameters()
    ring = SampleRing(100)
    ring.set_time_base(0, 1e-4)
    recorder = StreamRecorder(ring, 4)
    record = recorder.rows(6)                     # grows past its first capacity
    assert record.shape == (5, 6)
    record[:, :2] = [[1e-6, 2e-6], [5.0, 5.1], [10.0, 10.0], [190.0, math.nan], [3, 3]]
    controller = SimpleNamespace(extender_signal=5.1, clamp_signal=0.0, switch_count=3)
    recorder.hold(2, 6, 2e-6, controller)         # samples 2 to 5 not run
    recorder.write(10, np.full(6, 2e-6), MODE_FAULT, params)
    block = ring.read_since(10)
    assert block.first_index == 10 and len(block) == 6
    np.testing.assert_array_equal(block.position, [1e-6] + [2e-6] * 5)
    np.testing.assert_array_equal(block.extender_signal, [5.0] + [5.1] * 5)
    np.testing.assert_array_equal(block.clamp_signal, [10.0, 10.0, 0.0, 0.0, 0.0, 0.0])
    # measured 190 V: NU; unmeasured at 10 V: the amplifier's 200 V, NU; held at 0 V: NC
    assert list(block.engaged_clamp) == [CLAMP_NU, CLAMP_NU] + [CLAMP_NC] * 4
    assert list(block.mode) == [MODE_FAULT] * 6 and list(block.switch_count) == [3] * 6
    assert recorder.last_clamp_voltage == 0.0
