r"""
Iterative learning control for repeated profiles, by reference adjustment.

A lab raster scan repeats the same profile: the error of one pass tells the next pass
what to correct. The learning acts on the reference the closed loop is given, so it
works around any controller (the switching-aware one here) without touching it:

.. math::

    r_{j+1} = r^* + u_{j+1}, \qquad
    u_{j+1} = Q\left[u_j + \gamma\, \tilde e_j(\cdot + d)\right], \qquad
    \tilde e_j = \operatorname{median}(e_j, \dots, e_{j-m+1})

with ``r*`` the profile, ``e_j`` pass ``j``'s error (reference minus encoder, i.e. against
the profile: ``r* - measured``), ``m = memory`` the passes whose sample-by-sample median is
learnt (``m = 1``: the plain law; ``m = 3`` learns only what repeats in at least two of the
last three passes, so an event of one pass, such as a clamp change-over that comes a sample
earlier or a burst of extra switches, is not learnt and played back into the next pass),
``d = lead`` samples of look-ahead (the loop's delay),
``gamma`` the learning gain and ``Q`` a zero-phase low-pass filter (Butterworth, run
forwards and backwards) that keeps the learning to the band where it converges and stops
it from learning the noise (Bristow, Tharayil and Alleyne, "A survey of iterative learning
control", IEEE Control Systems Magazine 26(3), 2006, pp. 96-114).
"""

from __future__ import annotations

import math

import numpy as np
from piezoworm_ros.core.errors import ParameterError
import scipy.signal

__all__ = ['ReferenceLearning']


class ReferenceLearning:
    """
    Learn a reference correction for one axis over repetitions of one profile.

    Parameters
    ----------
    profile : ndarray
        The wanted positions, one per sample (m).
    sample_rate : float
        Sample rate (Hz).
    gain : float
        Learning gain ``gamma`` (0 < gain <= 1).
    lead : int
        Look-ahead in samples (>= 0).
    cutoff : float
        Cut-off of the zero-phase Q filter (Hz), below the Nyquist frequency.
    memory : int
        Passes whose sample-by-sample median error is learnt (>= 1).

    """

    def __init__(self, profile: np.ndarray, sample_rate: float, gain: float = 0.5,
                 lead: int = 2, cutoff: float = 100.0, memory: int = 1) -> None:
        self.profile = np.asarray(profile, dtype=float).copy()
        if self.profile.ndim != 1 or self.profile.size < 16 or \
                not np.all(np.isfinite(self.profile)):
            raise ParameterError('profile: at least 16 finite samples needed')
        if not (0.0 < gain <= 1.0):
            raise ParameterError(f'gain: must be in (0, 1], got {gain!r}')
        if lead < 0 or int(lead) != lead:
            raise ParameterError(f'lead: must be a whole number >= 0, got {lead!r}')
        if not (math.isfinite(cutoff) and 0.0 < cutoff < 0.5 * sample_rate):
            raise ParameterError(f'cutoff: must be in (0, {0.5 * sample_rate:g}) Hz, '
                                 f'got {cutoff!r}')
        if memory < 1 or int(memory) != memory:
            raise ParameterError(f'memory: must be a whole number >= 1, got {memory!r}')
        self.gain, self.lead, self.memory = float(gain), int(lead), int(memory)
        self._errors: list[np.ndarray] = []
        self.filter = scipy.signal.butter(2, cutoff, fs=sample_rate, output='sos')
        self.correction = np.zeros_like(self.profile)

    @property
    def reference(self) -> np.ndarray:
        """Next pass' reference, m."""
        return self.profile + self.correction

    def update(self, measured: np.ndarray) -> np.ndarray:
        """
        Learn from one pass' encoder readings.

        Parameters
        ----------
        measured : ndarray
            The pass' encoder reading at each profile sample (m).

        Returns
        -------
        ndarray
            The next pass' reference (m).

        """
        measured = np.asarray(measured, dtype=float)
        if measured.shape != self.profile.shape or not np.all(np.isfinite(measured)):
            raise ParameterError('measured: one finite value per profile sample needed')
        self._errors = (self._errors + [self.profile - measured])[-self.memory:]
        error = np.median(self._errors, axis=0) if self.memory > 1 else self._errors[-1]
        shifted = np.empty_like(error)
        shifted[:error.size - self.lead] = error[self.lead:]
        shifted[error.size - self.lead:] = error[-1]
        self.correction = scipy.signal.sosfiltfilt(self.filter,
                                                   self.correction + self.gain * shifted)
        return self.reference
