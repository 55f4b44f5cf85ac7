"""
Each batch's samples as the loop ran them, written into the axis' sample stream.

ROS-free. The closed loop fills a record per sample (:data:`RECORD_ROWS`); the
:class:`StreamRecorder` completes it (the samples a fault left unrun, the clamp voltage a
backend does not measure) and writes it to the :class:`SampleRing` the node publishes.
"""

from __future__ import annotations

import math

import numpy as np
from piezoworm_ros.core.axis.sample_stream import SampleRing
from piezoworm_ros.core.backends.sample_batch import RECORD_ROWS
from piezoworm_ros.core.model.params import AmplifierParameters, AxisParameters
from piezoworm_ros.core.simulation import engaged_clamp


def clamp_voltage(measured, clamp_signal, amplifier: AmplifierParameters):
    """Return the measured clamp voltage, or (nan) the amplifier's output for the signal."""
    if not np.all(np.isnan(measured)):
        return measured
    return np.clip(np.asarray(clamp_signal, dtype=float) * amplifier.gain, 0.0,
                   amplifier.max_output_voltage)


class StreamRecorder:
    """
    The record of the batch in progress and the stream it goes to.

    Parameters
    ----------
    ring : SampleRing
        The axis' sample stream.
    capacity : int
        Samples of the largest batch expected (the record grows if one is larger).

    """

    def __init__(self, ring: SampleRing, capacity: int) -> None:
        self.ring = ring
        self._record = np.zeros((RECORD_ROWS, max(1, capacity)))
        #: Clamp voltage at the last sample (V), measured or modelled.
        self.last_clamp_voltage = 0.0

    def rows(self, n: int) -> np.ndarray:
        """Return the record for a batch of ``n`` samples (rows of :data:`RECORD_ROWS`)."""
        if self._record.shape[1] < n:
            self._record = np.zeros((RECORD_ROWS, n))
        return self._record

    def hold(self, first: int, n: int, reading: float, controller) -> None:
        """Record samples ``first`` to ``n``, not run (fault): the held reading and outputs."""
        record = self._record
        record[0, first:n] = reading
        record[1, first:n] = controller.extender_signal
        record[2, first:n] = controller.clamp_signal
        record[3, first:n] = math.nan
        record[4, first:n] = controller.switch_count

    def write(self, index: int, references: np.ndarray, mode: int,
              params: AxisParameters) -> None:
        """Write the batch (its ``references``) to the stream from stream index ``index``."""
        n = len(references)
        record = self._record
        volts = record[3, :n]
        unmeasured = np.isnan(volts)
        if unmeasured.any():
            volts[unmeasured] = clamp_voltage(math.nan, record[2, :n][unmeasured],
                                              params.amplifier)
        self.last_clamp_voltage = float(volts[-1])
        pp = params.plant
        self.ring.write(index, record[0, :n], references, record[1, :n], record[2, :n],
                        engaged_clamp(record[3, :n], pp.nu_threshold_voltage,
                                      pp.nc_threshold_voltage),
                        mode, record[4, :n])
