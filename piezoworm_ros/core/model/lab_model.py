"""
The lab model: the ideal lumped plant plus the error sources of the paper's rig.

``model = 'ideal'`` is the paper's lumped model with ideal parts (every effect below off,
the defaults of :class:`~piezoworm_ros.core.model.params.AxisParameters`); ``model = 'lab'``
switches on, each as its own parameter group:

- ``disturbance``: floor vibration and air as a band-limited random force on the slide
  (:class:`BandLimitedDisturbance`);
- ``hysteresis``: the extender's rate-independent hysteresis, a Prandtl-Ishlinskii
  operator between the extender signal and the force it makes
  (:mod:`~piezoworm_ros.core.model.hysteresis`);
- ``glitch``: the clamps' change-over glitch, each pad's preload pushing the slide while
  it grips or lets go (:func:`glitch_vector`, :func:`glitch_force`);
- ``coupling``: the stacked axes' non-orthogonality, each slide's acceleration pushing the
  other (two-axis stage only, :class:`~piezoworm_ros.core.simulation.StageSimulation`).

Every value of :func:`lab_parameters` and its reason is in ``docs/lab_model.md``.
"""

from __future__ import annotations

import dataclasses
import math

from numba import njit
import numpy as np
from piezoworm_ros.core.errors import ParameterError
from piezoworm_ros.core.model.params import (AmplifierParameters, AxisParameters,
                                             CouplingParameters, DisturbanceParameters,
                                             GlitchParameters, HysteresisParameters,
                                             PlantParameters)

__all__ = ['MODELS', 'BandLimitedDisturbance', 'glitch_force', 'glitch_vector',
           'lab_parameters', 'model_parameters']

MODELS = ('ideal', 'lab')

#: The lab model's effects (docs/lab_model.md gives the reason of every value).
LAB_DISTURBANCE = DisturbanceParameters(force_rms=0.0, displacement_rms=5.5e-9,
                                        center_frequency=0.5, bandwidth=0.6)
LAB_HYSTERESIS = HysteresisParameters(width=0.12, operators=8)
LAB_GLITCH = GlitchParameters(nu_preload_force=16.0, nc_preload_force=-11.0)
LAB_COUPLING = CouplingParameters(non_orthogonality=math.radians(0.5))


def lab_parameters(base: AxisParameters | None = None) -> AxisParameters:
    """Return ``base`` (default: the paper's axis) with every lab effect on at its lab value."""
    base = base if base is not None else AxisParameters()
    return dataclasses.replace(base, disturbance=LAB_DISTURBANCE, hysteresis=LAB_HYSTERESIS,
                               glitch=LAB_GLITCH, coupling=LAB_COUPLING)


def model_parameters(model: str, base: AxisParameters | None = None) -> AxisParameters:
    """Return the axis parameters of model ``'ideal'`` (``base`` as it is) or ``'lab'``."""
    if model not in MODELS:
        raise ParameterError(f'model: must be one of {", ".join(MODELS)}, got {model!r}')
    base = base if base is not None else AxisParameters()
    return base if model == 'ideal' else lab_parameters(base)


# ----------------------------------------------------------------------------- glitch

G_NU_FORCE, G_NC_FORCE, G_NU_SLOPE, G_NU_THRESHOLD, G_NU_FULL, G_NC_SLOPE, \
    G_NC_THRESHOLD, G_NC_FULL = range(8)


def glitch_vector(glitch: GlitchParameters, plant: PlantParameters,
                  amplifier: AmplifierParameters) -> np.ndarray:
    """
    Pack the glitch for :func:`glitch_force` (float64[8]).

    A clamp's full capacity is its capacity at the end of the clamp voltage range that
    engages it: ``max_output_voltage`` for the NU clamp, 0 V for the NC clamp.
    """
    v = np.zeros(8)
    v[G_NU_FORCE], v[G_NC_FORCE] = glitch.nu_preload_force, glitch.nc_preload_force
    v[G_NU_SLOPE], v[G_NU_THRESHOLD] = plant.nu_friction_slope, plant.nu_threshold_voltage
    v[G_NC_SLOPE], v[G_NC_THRESHOLD] = plant.nc_friction_slope, plant.nc_threshold_voltage
    v[G_NU_FULL] = plant.nu_capacity(amplifier.max_output_voltage)
    v[G_NC_FULL] = plant.nc_capacity(0.0)
    return v


@njit(cache=True, inline='always')
def _bump(capacity, full):
    g = min(max(capacity / full, 0.0), 1.0) if full > 0.0 else 0.0
    return 4.0 * g * (1.0 - g)


@njit(cache=True, inline='always')
def glitch_force(g, clamp_voltage):
    """
    Force of the clamps' preload on the slide at a clamp voltage (N).

    ``F_NU b(g_NU) + F_NC b(g_NC)`` with ``g`` each clamp's grip fraction and ``b(g) =
    4 g (1 - g)``; 0 with both forces 0.
    """
    if g[G_NU_FORCE] == 0.0 and g[G_NC_FORCE] == 0.0:
        return 0.0
    cap_nu = g[G_NU_SLOPE] * (clamp_voltage - g[G_NU_THRESHOLD])
    cap_nc = g[G_NC_SLOPE] * (clamp_voltage - g[G_NC_THRESHOLD])
    return (g[G_NU_FORCE] * _bump(cap_nu, g[G_NU_FULL])
            + g[G_NC_FORCE] * _bump(cap_nc, g[G_NC_FULL]))


# ------------------------------------------------------------------------ disturbance

class BandLimitedDisturbance:
    """
    Band-limited random signal: white noise through a second-order band-pass filter.

    The band is ``center_frequency -+ bandwidth / 2`` (a first-order Butterworth band-pass,
    so second order overall, -20 dB per decade on each side); the output is scaled so its
    stationary RMS is ``rms``. The filter starts in its stationary state (at least one
    second, and five band-width time constants, of noise is run through and dropped) and
    keeps its state across calls, so consecutive calls continue one stream.

    Parameters
    ----------
    params : DisturbanceParameters
        The band.
    sample_rate : float
        Sample rate of the force values (Hz).
    rng : numpy.random.Generator
        The noise source (a stream of its own: the encoder noise is not disturbed).
    rms : float
        Stationary RMS of the output (N for a force, m for a displacement).

    """

    def __init__(self, params: DisturbanceParameters, sample_rate: float,
                 rng: np.random.Generator, rms: float) -> None:
        self.params = params
        self.rng = rng
        low = params.center_frequency - 0.5 * params.bandwidth
        high = params.center_frequency + 0.5 * params.bandwidth
        if not 0.0 < low < high < 0.5 * sample_rate:
            raise ParameterError(f'disturbance: band {low:g}-{high:g} Hz does not fit below '
                                 f'the Nyquist frequency {0.5 * sample_rate:g} Hz')
        # imported here: scipy.signal costs every process that imports the model a second
        from scipy.signal import butter, lfilter
        self._lfilter = lfilter
        self.b, self.a = butter(1, [low, high], btype='bandpass', fs=sample_rate)
        impulse = np.zeros(int(20 * sample_rate / params.bandwidth) + 1000)
        impulse[0] = 1.0
        gain = math.sqrt(float(np.sum(lfilter(self.b, self.a, impulse) ** 2)))
        self.scale = rms / gain
        self.zi = np.zeros(max(len(self.a), len(self.b)) - 1)
        self.sample(int(sample_rate * max(1.0, 5.0 / params.bandwidth)))

    def sample(self, n: int) -> np.ndarray:
        """Draw the next ``n`` values."""
        white = self.rng.normal(0.0, 1.0, n)
        out, self.zi = self._lfilter(self.b, self.a, white, zi=self.zi)
        return self.scale * out
