"""
The axes' recorded ``~/samples`` put on one time grid: the profile flyer's collected data.

Sample ``k`` of the grid is at ``start + k * period`` for ``0 <= k < n``, ``n = round(duration
/ period)``: the window over which the stage computes a profile's eq. 11. An axis' first
message is placed on the grid by its time; every later one by its loop sample number
(``first_index``), so that rounding never moves a message by one sample, and lost samples (a
gap) stay missing (NaN), never filled in.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
from piezoworm_ros.ros.cdr import read_axis_samples

__all__ = ['FIELDS', 'SampleGrid', 'samples_on_grid']

#: the per-sample fields kept of each axis
FIELDS = ('position', 'setpoint', 'error', 'engaged_clamp')
#: s, the sample period assumed when no message came (the axes' 10 kHz)
DEFAULT_PERIOD = 1e-4


@dataclass
class SampleGrid:
    """
    The samples of every axis on the window's grid.

    Attributes
    ----------
    start : float
        s (ROS time) of grid point 0.
    period : float
        s between grid points (the axes' sample period).
    values : mapping
        Field name (:data:`FIELDS`) -> array (axes, points), NaN where an axis has no sample.
    present : numpy.ndarray
        Bool (axes, points): the axis has a sample there.

    """

    start: float
    period: float
    values: Mapping[str, np.ndarray]
    present: np.ndarray


def samples_on_grid(recorded: Mapping[str, Sequence[bytes]], axes: Sequence[str],
                    start: float, duration: float) -> SampleGrid:
    """
    Put raw ``AxisSamples`` messages (per axis, in arrival order) on the window's grid.

    Parameters
    ----------
    recorded : mapping
        Axis name -> its serialized ``piezoworm_interfaces/AxisSamples`` messages.
    axes : sequence of str
        The axes, in the grid's row order.
    start, duration : float
        The window: its start (s, ROS time) and length (s).

    Returns
    -------
    SampleGrid
        The grid (samples outside the window left out).

    """
    messages = {a: [read_axis_samples(m) for m in recorded.get(a, ())] for a in axes}
    periods = [m.sample_period for msgs in messages.values() for m in msgs
               if m.sample_period > 0.0]
    period = float(periods[0]) if periods else DEFAULT_PERIOD
    n = max(0, int(round(duration / period)))
    values = {f: np.full((len(axes), n), np.nan) for f in FIELDS}
    present = np.zeros((len(axes), n), dtype=bool)
    for i, a in enumerate(axes):
        offset = None   # grid index minus loop sample number
        for m in messages[a]:
            size = m.position.size
            if size == 0:
                continue
            if offset is None:
                first = m.first_sample_time.sec + 1e-9 * m.first_sample_time.nanosec
                offset = int(round((first - start) / period)) - int(m.first_index)
            ks = int(m.first_index) + offset + np.arange(size)
            keep = (ks >= 0) & (ks < n)
            if not np.any(keep):
                continue
            k = ks[keep]
            for f in FIELDS:
                values[f][i, k] = np.asarray(getattr(m, f), dtype=float)[keep]
            present[i, k] = True
    return SampleGrid(start=float(start), period=period, values=values, present=present)
