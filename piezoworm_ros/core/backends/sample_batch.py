"""
Closed-loop samples in batches: the loop's hot path, generic or a backend's fast path.

ROS-free. The loop runs each batch of samples through :func:`run_samples_per_sample`
(per sample ``read``, :func:`~piezoworm_ros.core.control.controller.controller_step`, ``write``:
works with any :class:`~piezoworm_ros.core.backends.base.AxisBackend`), unless the backend offers
the faster equivalent :class:`SampleBatches` (the simulated backend runs it compiled). That
is an optimisation the loop asks for, not part of the driver interface.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Protocol, runtime_checkable

import numpy as np
from piezoworm_ros.core.backends.base import AxisBackend, FAULT_BITS
from piezoworm_ros.core.control.controller import C_SWITCHES, controller_step
from piezoworm_ros.core.errors import BackendError

#: Rows of a batch record: reading (m), extender and clamp signals (V), clamp amplifier
#: output at the sample (V; nan if the backend does not measure it), switch count.
RECORD_ROWS = 5


@dataclass(frozen=True)
class SampleRun:
    """
    What a batch run did.

    Attributes
    ----------
    completed : int
        Samples run to the end (read, controller step, write).
    last_reading : float
        Encoder reading of the last sample read, m (nan if none).
    reading_sum : float
        Sum of the readings of the completed samples, m.
    limit_exceeded : bool
        The run stopped because the following error of its last sample exceeded the limit.
    error : BackendError or None
        Raised by ``read``/``write`` (or a fault bit of the reading) at sample
        ``completed``; the run stopped there.

    """

    completed: int
    last_reading: float
    reading_sum: float
    limit_exceeded: bool = False
    error: BackendError | None = None


@runtime_checkable
class SampleBatches(Protocol):
    """A backend's own (faster) equivalent of :func:`run_samples_per_sample`."""

    def run_samples(self, t0: float, sample_time: float, references: np.ndarray,
                    controller_state: np.ndarray, controller_params: np.ndarray,
                    error_limit: float, record: np.ndarray | None = None) -> SampleRun:
        ...


def run_samples_per_sample(backend: AxisBackend, t0: float, sample_time: float,
                           references: np.ndarray, controller_state: np.ndarray,
                           controller_params: np.ndarray, error_limit: float,
                           record: np.ndarray | None = None) -> SampleRun:
    """
    Run consecutive closed-loop samples: per sample ``read``, controller, ``write``.

    Sample ``i`` is at ``t0 + i * sample_time`` with position reference ``references[i]``
    (m); the controller is :func:`~piezoworm_ros.core.control.controller.controller_step` on the
    given state and parameter arrays (updated in place). The run stops after the first
    sample whose following error ``|reference - reading|`` exceeds ``error_limit`` (m;
    ``inf``: never), or at a :class:`BackendError` of ``read``/``write`` or a reading with a
    fault bit (returned, not raised). ``record``, if given (shape ``(RECORD_ROWS, >=
    len(references))``), receives per completed sample the rows of :data:`RECORD_ROWS`.
    """
    total = 0.0
    reading = math.nan
    read, write = backend.read, backend.write
    for i in range(len(references)):
        t = t0 + i * sample_time
        try:
            latched = read(t)
            reading = latched.position
            if latched.status & FAULT_BITS:
                reason = backend.status.reason or f'status bits 0x{latched.status:x}'
                return SampleRun(i, reading, total, error=BackendError(reason))
            extender, clamp = controller_step(controller_state, controller_params,
                                              references[i], reading)
            if record is not None:
                record[:, i] = (reading, extender, clamp, latched.clamp_voltage,
                                controller_state[C_SWITCHES])
            write(t, extender, clamp)
        except BackendError as exc:
            return SampleRun(i, reading, total, error=exc)
        total += reading
        following_error = references[i] - reading
        if following_error > error_limit or following_error < -error_limit:
            return SampleRun(i + 1, reading, total, limit_exceeded=True)
    return SampleRun(len(references), reading, total)
