r"""
Linear model of one piezoworm axis while one clamp holds the slide, and its ZOH discretisation.

While a clamp grips without slipping, the slide moves rigidly with that clamp and the
model of eqs. (1)-(4) is linear. With the NU clamp engaged (the case of eq. 9) the
states are ``x_NU, v_NU, x_NC, v_NC`` and

.. math::

    (m_{NU} + m_s) \ddot x_{NU} &= F_p - c_{NU} \dot x_{NU} - k_{NU} x_{NU} \\
    m_{NC} \ddot x_{NC} &= -F_p - c_{NC} \dot x_{NC} - k_{NC} x_{NC} \\
    F_p &= \frac{k_p L_{max}}{V_{max}} G_a u_{EXT} - k_p (x_{NU} - x_{NC})

with ``G_a`` the amplifier gain and ``u_EXT`` the extender signal in signal volts. The
output is the slide position (``x_NU``). With the NC clamp engaged the roles swap
(the slide mass joins the NC clamp and the extender pushes it in -x); for symmetric
parameters that model is exactly the negative of the NU one, which is the paper's
``G_NC(z) = -G_NU(z)``.

Units: :func:`continuous_state_space` works in SI (metres, seconds, volts) unless an
``output_scale`` is given; :func:`discrete_plant_tf` returns the output in micrometres per
signal volt so its coefficients compare directly with eq. (9):

    G(z) = (0.282 z^-1 + 0.363 z^-2 + 0.315 z^-3 + 0.139 z^-4)
         / (1 - 0.407 z^-1 + 0.436 z^-2 + 0.102 z^-3 + 0.544 z^-4)

Table I's defaults reproduce these to better than 1e-3 per coefficient.
"""

from __future__ import annotations

import math

import numpy as np
from piezoworm_ros.core.errors import ParameterError
from piezoworm_ros.core.model.params import PlantParameters
import scipy.linalg

__all__ = ['continuous_state_space', 'discrete_plant_tf', 'dc_gain']

_CLAMPS = ('NU', 'NC')


def _zero_order_hold(a: np.ndarray, b: np.ndarray, sample_time: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Discretise ``dx/dt = a x + b u`` with the input held over ``sample_time`` (ZOH)."""
    n, m = a.shape[0], b.shape[1]
    block = np.zeros((n + m, n + m))
    block[:n, :n], block[:n, n:] = a, b
    phi = scipy.linalg.expm(block * sample_time)
    return phi[:n, :n], phi[:n, n:]


def _check_positive(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
        raise ParameterError(f'{name}: must be a finite number > 0, got {value!r}')


def continuous_state_space(
        plant: PlantParameters,
        amplifier_gain: float = 20.0,
        engaged_clamp: str = 'NU',
        output_scale: float = 1.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """
    Continuous linear model of one axis with the slide rigidly on one clamp.

    Parameters
    ----------
    plant : PlantParameters
        Masses, flexures and extender of the axis (SI units).
    amplifier_gain : float, optional
        Piezo volts per signal volt (20 in the paper).
    engaged_clamp : {'NU', 'NC'}, optional
        Clamp that carries the slide; the other clamp is free on its flexure.
    output_scale : float, optional
        Factor applied to the slide position in the output (1 gives metres, 1e6
        micrometres).

    Returns
    -------
    A, B, C, D : numpy.ndarray
        State-space matrices for states ``[x_NU, v_NU, x_NC, v_NC]`` (m, m/s), input
        ``u_EXT`` (signal volts) and output ``output_scale`` times the slide position.

    Raises
    ------
    ParameterError
        If ``amplifier_gain`` or ``output_scale`` is not a finite positive number, or
        ``engaged_clamp`` is neither 'NU' nor 'NC'.

    """
    _check_positive('amplifier_gain', amplifier_gain)
    _check_positive('output_scale', output_scale)
    if engaged_clamp not in _CLAMPS:
        raise ParameterError(f"engaged_clamp: must be 'NU' or 'NC', got {engaged_clamp!r}")
    on_nu = engaged_clamp == 'NU'
    m_nu = plant.nu_clamp_mass + (plant.slide_mass if on_nu else 0.0)
    m_nc = plant.nc_clamp_mass + (0.0 if on_nu else plant.slide_mass)
    k_nu, k_nc = plant.nu_flexure_stiffness, plant.nc_flexure_stiffness
    c_nu, c_nc = plant.nu_flexure_damping, plant.nc_flexure_damping
    k_p = plant.extender_stiffness
    force_per_signal_volt = plant.extender_force_per_volt * amplifier_gain  # N per signal V

    a = np.array([
        [0.0, 1.0, 0.0, 0.0],
        [-(k_nu + k_p) / m_nu, -c_nu / m_nu, k_p / m_nu, 0.0],
        [0.0, 0.0, 0.0, 1.0],
        [k_p / m_nc, 0.0, -(k_nc + k_p) / m_nc, -c_nc / m_nc],
    ])
    b = np.array([[0.0], [force_per_signal_volt / m_nu], [0.0], [-force_per_signal_volt / m_nc]])
    c = np.zeros((1, 4))
    c[0, 0 if on_nu else 2] = output_scale
    d = np.zeros((1, 1))
    return a, b, c, d


def discrete_plant_tf(
        plant: PlantParameters,
        amplifier_gain: float = 20.0,
        sample_time: float = 1e-4,
        engaged_clamp: str = 'NU',
) -> tuple[np.ndarray, np.ndarray]:
    """
    Discrete plant of eq. (9): extender signal (V) to slide position (um), ZOH.

    Parameters
    ----------
    plant : PlantParameters
        Masses, flexures and extender of the axis (SI units).
    amplifier_gain : float, optional
        Piezo volts per signal volt (20 in the paper).
    sample_time : float, optional
        Zero-order-hold sampling period in seconds (1e-4 s, 10 kHz in the paper).
    engaged_clamp : {'NU', 'NC'}, optional
        Clamp that carries the slide. 'NU' is eq. (9); 'NC' gives (for symmetric
        parameters) its negative.

    Returns
    -------
    num, den : numpy.ndarray
        Five coefficients each, in ascending powers of z^-1, with ``den[0] == 1`` and
        ``num[0] == 0`` (the ZOH plant has no direct feedthrough). The gain is in
        micrometres of slide travel per signal volt.

    Raises
    ------
    ParameterError
        If ``sample_time`` or ``amplifier_gain`` is not a finite positive number.

    """
    _check_positive('sample_time', sample_time)
    a, b, c, d = continuous_state_space(plant, amplifier_gain, engaged_clamp, output_scale=1e6)
    ad, bd = _zero_order_hold(np.asarray(a, dtype=float), np.asarray(b, dtype=float),
                              sample_time)
    cd, dd = np.asarray(c, dtype=float), np.asarray(d, dtype=float)
    # single input, single output: den = det(zI - Ad), num = det(zI - Ad + Bd Cd) + (D - 1) den
    # (scipy.signal.ss2tf's formula; scipy.signal itself costs every process a second to import)
    den = np.poly(ad)
    num = np.poly(ad - bd @ cd) + (float(dd.reshape(-1)[0]) - 1.0) * den
    num, den = num / den[0], den / den[0]
    num[0] = 0.0  # exactly zero for a strictly proper ZOH model; remove round-off
    return num, den


def dc_gain(num: np.ndarray, den: np.ndarray) -> float:
    """
    Steady-state gain of a discrete transfer function in powers of z^-1.

    Parameters
    ----------
    num, den : array_like
        Numerator and denominator coefficients in ascending powers of z^-1.

    Returns
    -------
    float
        ``sum(num) / sum(den)``, the value of the transfer function at z = 1.

    Raises
    ------
    ZeroDivisionError
        If the transfer function has a pole at z = 1.

    """
    den_sum = float(np.sum(den))
    if den_sum == 0.0:
        raise ZeroDivisionError('transfer function has a pole at z = 1 (no finite DC gain)')
    return float(np.sum(num)) / den_sum
